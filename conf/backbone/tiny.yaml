# Random-init, seeded Wan2.1-VACE of the real depth (30 blocks, VACE at 0,2,…,28) with tiny
# widths (hidden 32): the embedded default, fast on a CPU. transformer/vae null = the
# built-in tiny configs (vidihand/backbone/configs.py).
source: tiny
seed: 0
transformer: null
vae: null
text:
  seed: 0
  num_tokens: 8
precision: fp32
vace_checkpoint: null
extraction: sample      # sample (ViDiHand: VACE sampling pass to the tap) | noised_latents (the "Pretrained T2V"
                        # row: the clip's own latents noised to the tap's sigma, one call, no VACE context)
random_init: false      # true: the "Randomly initialised" row (same architecture, fresh weights, pretrained VAE)
random_seed: 0
# The sampling schedule extraction uses with this backbone (extract.sampler / extract.taps
# default to these). 10 steps keep the CPU demo quick; L15_s7 is the paper's operating point
# τ = 0.7 at 10 steps (the paper: L15_s34 of 50).
sampler:
  num_steps: 10
  shift: 5.0
  guidance_scale: 1.0
  base_seed: 0
  conditioning_scale: 1.0
default_taps: [L15_s7]
