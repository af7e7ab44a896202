# @package _global_
# Decoder-component ablation: w/o ray-space PE (docs/sweeps.md; conf/ablation/none.yaml)
ablation_name: no_ray_pe
decoder:
  model:
    ray_pe: false
