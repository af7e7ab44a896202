# @package _global_
# Tab. "Backbone adaptation ablation", row "Joint+Mesh overlay" (selected): the main run's Stage 1a + 1b
# (the same decoder as ablation_layer's L15_s34, trained once in its run tree)
paths:
  root: runs/ablation_arctic
