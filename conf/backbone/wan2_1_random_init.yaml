# The backbone-comparison row "Randomly initialised" (paper tex:375): the Wan2.1-VACE-1.3B
# architecture (the folder's transformer config) with fresh seeded weights; the VAE stays the
# folder's pretrained one, so the decoder sees the same latents through an untrained transformer.
# Without fine-tuning (finetune.enabled=false) this is the untrained row; the VAE identity is unchanged.
#   python -m pipeline run backbone=wan2_1_random_init backbone.path=/models/Wan2.1-VACE-1.3B-diffusers finetune.enabled=false
defaults:
  - wan2_1_vace_1_3b
  - _self_
random_init: true
random_seed: 0
