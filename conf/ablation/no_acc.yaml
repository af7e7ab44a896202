# @package _global_
# Loss-term ablation: w/o accel. smooth (docs/sweeps.md; conf/ablation/none.yaml)
ablation_name: no_acc
decoder:
  train:
    losses:
      disable: [acc]
