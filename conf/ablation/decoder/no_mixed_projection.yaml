# @package _global_
# Tab. "Decoder-component ablation", row "w/o Mixed-Projection solve" (free t_xy regression)
paths:
  root: runs/ablation_decoder/no_mixed_projection
decoder:
  model:
    mixed_projection: false
