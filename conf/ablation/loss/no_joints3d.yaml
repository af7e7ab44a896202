# @package _global_
# Tab. "Loss-term ablation on ARCTIC", row "w/o 3D joint L1"
paths:
  root: runs/ablation_loss/no_joints3d
decoder:
  train:
    losses:
      disable: [joints3d]
