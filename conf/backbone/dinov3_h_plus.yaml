# The backbone-comparison row DINOv3-H+ (840M, paper tex:375). Not available here: its image
# weights are not in this environment (nothing is downloaded) and this repository has no per-frame
# patch-feature extractor for it; selecting it is refused with what is missing (exit 2).
source: dinov3
path: null
precision: bf16
vace_checkpoint: null
extraction: sample
random_init: false
random_seed: 0
sampler:
  num_steps: 50
  shift: 5.0
  guidance_scale: 1.0
  base_seed: 0
  conditioning_scale: 1.0
default_taps: [L15_s34]
