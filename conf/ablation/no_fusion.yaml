# @package _global_
# Decoder-component ablation: w/o Hand-Joint Fusion (docs/sweeps.md; conf/ablation/none.yaml)
ablation_name: no_fusion
decoder:
  model:
    fusion: false
