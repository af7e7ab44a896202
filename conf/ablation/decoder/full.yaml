# @package _global_
# Tab. "Decoder-component ablation", row "Full decoder" (the full design: the same decoder as ablation_layer's L15_s34, trained once in its run tree)
paths:
  root: runs/ablation_arctic
