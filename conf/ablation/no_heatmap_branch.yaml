# @package _global_
# Decoder-component ablation: w/o Joint-Heatmap Branch (docs/sweeps.md; conf/ablation/none.yaml)
ablation_name: no_heatmap_branch
decoder:
  model:
    heatmap_branch: false
