# @package _global_
# Tab. "Loss-term ablation on ARCTIC", row "w/o shape cons."
paths:
  root: runs/ablation_loss/no_shape_con
decoder:
  train:
    losses:
      disable: [shape_con]
