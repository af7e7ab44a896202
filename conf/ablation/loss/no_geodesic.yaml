# @package _global_
# Tab. "Loss-term ablation on ARCTIC", row "w/o geodesic" (element-wise MSE on the rotation matrices)
paths:
  root: runs/ablation_loss/no_geodesic
decoder:
  train:
    losses:
      rotation_loss: mse
