# @package _global_
# Tab. "Backbone adaptation ablation", row "Mesh overlay" (the supplementary's control): Stage 1b
# alone, from the released VACE branch (no EgoDex Stage 1a), 25k steps on 8 GPUs on ARCTIC + HOT3D
# (weights 0.283 / 0.717), matching Stage 1a's step budget; features of ARCTIC only
defaults:
  - override /dataset: mix
  - override /finetune: paper
paths:
  root: runs/ablation_adaptation/mesh_overlay
encode:
  kinds: [mesh]
  splits: [train]
  num_actors: 8
  num_gpus: 1
finetune:
  enabled: true
  order: [mesh]
  phases:
    mesh:
      init_from: null
      steps: 25000
      datasets: [arctic, hot3d]
      dataset_weights: {arctic: 0.283, hot3d: 0.717}
  phase_workers:
    mesh: 8
  use_gpu: true
extract:
  vace_checkpoint: null               # this run's own Stage 1b
  datasets: [arctic]
