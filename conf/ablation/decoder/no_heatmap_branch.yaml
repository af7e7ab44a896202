# @package _global_
# Tab. "Decoder-component ablation", row "w/o Joint-Heatmap Branch" (direct 2D regression)
paths:
  root: runs/ablation_decoder/no_heatmap_branch
decoder:
  model:
    heatmap_branch: false
