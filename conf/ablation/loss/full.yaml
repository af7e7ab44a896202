# @package _global_
# Tab. "Loss-term ablation on ARCTIC", row "Full design" (the full design: the same decoder as ablation_layer's L15_s34, trained once in its run tree)
paths:
  root: runs/ablation_arctic
