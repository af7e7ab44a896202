# @package _global_
# Tab. "Decoder-component ablation", row "w/o ray-space PE"
paths:
  root: runs/ablation_decoder/no_ray_pe
decoder:
  model:
    ray_pe: false
