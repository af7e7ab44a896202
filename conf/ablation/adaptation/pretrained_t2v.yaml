# @package _global_
# Tab. "Backbone adaptation ablation", row "Pretrained T2V": the clip's own latents noised to
# the tap's sigma, one call of the base T2V blocks (no VACE context), no fine-tuning
defaults:
  - override /backbone: wan2_1_t2v_noised
paths:
  root: runs/ablation_adaptation/pretrained_t2v
extract:
  vace_checkpoint: null
