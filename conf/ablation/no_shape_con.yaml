# @package _global_
# Loss-term ablation: w/o shape cons. (docs/sweeps.md; conf/ablation/none.yaml)
ablation_name: no_shape_con
decoder:
  train:
    losses:
      disable: [shape_con]
