# @package _global_
# Loss-term ablation: w/o 3D joint L1 (docs/sweeps.md; conf/ablation/none.yaml)
ablation_name: no_joints3d
decoder:
  train:
    losses:
      disable: [joints3d]
