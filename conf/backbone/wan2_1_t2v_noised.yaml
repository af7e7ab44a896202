# The backbone-comparison row "Pretrained T2V" (paper tex:375): Wan2.1-VACE-1.3B with its VACE
# hints off, i.e. the base text-to-video transformer, read in one call on the clip's own VAE latents
# noised to the tap's sigma (no sampling trajectory, no VACE context; vidihand/backbone/modes.py).
# Fine-tuning does not apply (it trains the VACE branch, which is off here): finetune.enabled=false.
#   python -m pipeline run backbone=wan2_1_t2v_noised backbone.path=/models/Wan2.1-VACE-1.3B-diffusers finetune.enabled=false
defaults:
  - wan2_1_vace_1_3b
  - _self_
extraction: noised_latents
