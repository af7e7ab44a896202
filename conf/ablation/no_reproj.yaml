# @package _global_
# Loss-term ablation: w/o 2D reproj (docs/sweeps.md; conf/ablation/none.yaml)
ablation_name: no_reproj
decoder:
  train:
    losses:
      disable: [reproj]
