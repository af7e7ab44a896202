# The real Wan2.1-VACE-1.3B from a local diffusers-format folder (model_index.json,
# transformer/, vae/, text_encoder/, tokenizer/). Nothing is downloaded.
source: folder
path: ???
prompt: ""              # encoded once with the folder's umT5, stored beside the feature cache
precision: bf16         # bf16 autocast on GPU
vace_checkpoint: null   # a fine-tuned VACE-branch safetensors (the finetune stage's output)
extraction: sample      # sample (ViDiHand: VACE sampling pass to the tap) | noised_latents (the "Pretrained T2V"
                        # row: the clip's own latents noised to the tap's sigma, one call, no VACE context)
random_init: false      # true: the "Randomly initialised" row (same architecture, fresh weights, pretrained VAE)
random_seed: 0
# The paper's sampling schedule: UniPC flow matching, 50 steps, shift 5, no guidance; tap L15_s34 (τ≈0.7).
sampler:
  num_steps: 50
  shift: 5.0
  guidance_scale: 1.0
  base_seed: 0
  conditioning_scale: 1.0
default_taps: [L15_s34]
