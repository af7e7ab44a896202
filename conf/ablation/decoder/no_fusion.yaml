# @package _global_
# Tab. "Decoder-component ablation", row "w/o Hand-Joint Fusion"
paths:
  root: runs/ablation_decoder/no_fusion
decoder:
  model:
    fusion: false
