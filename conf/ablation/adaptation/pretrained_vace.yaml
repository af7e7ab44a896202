# @package _global_
# Tab. "Backbone adaptation ablation", row "Pretrained VACE": the released VACE branch, not fine-tuned
paths:
  root: runs/ablation_adaptation/pretrained_vace
extract:
  vace_checkpoint: null
