# @package _global_
# Decoder-component ablation: w/o Mixed-Projection solve (docs/sweeps.md; conf/ablation/none.yaml)
ablation_name: no_mixed_projection
decoder:
  model:
    mixed_projection: false
