# @package _global_
# Tab. "Backbone adaptation ablation", row "Randomly initialized": the Wan2.1-VACE architecture
# with fresh seeded weights (the pretrained VAE kept), no fine-tuning
defaults:
  - override /backbone: wan2_1_random_init
paths:
  root: runs/ablation_adaptation/random_init
extract:
  vace_checkpoint: null
