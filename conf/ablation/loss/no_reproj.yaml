# @package _global_
# Tab. "Loss-term ablation on ARCTIC", row "w/o 2D reproj"
paths:
  root: runs/ablation_loss/no_reproj
decoder:
  train:
    losses:
      disable: [reproj]
