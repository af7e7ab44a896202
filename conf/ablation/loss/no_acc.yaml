# @package _global_
# Tab. "Loss-term ablation on ARCTIC", row "w/o accel. smooth"
paths:
  root: runs/ablation_loss/no_acc
decoder:
  train:
    losses:
      disable: [acc]
