# @package _global_
# Loss-term ablation: w/o geodesic (element-wise MSE on rotation matrices) (docs/sweeps.md; conf/ablation/none.yaml)
ablation_name: no_geodesic
decoder:
  train:
    losses:
      rotation_loss: mse
