# @package _global_
# The full decoder and loss (the paper's selected configuration). The options of this group
# each remove one decoder component or loss term, the rows of the paper's decoder-component and
# loss-term ablations, so that one sweep covers a whole table:
#   python -m pipeline run -m ablation=none,no_ray_pe,no_heatmap_branch,no_fusion,no_mixed_projection \
#       'paths.root=runs/arctic_${ablation_name}'
# (docs/sweeps.md). `ablation_name` names the option, for a run tree per variant.
ablation_name: none
