# @package _global_
# The paper's main result (Tab. "Comparison on three egocentric benchmarks"), end to end in one run
# tree: docs/reproducing.md. Add the four dataset roots and the two model folders:
#   python -m pipeline run experiment=vidihand_paper \
#       paths.datasets.egodex=/data/egodex paths.datasets.arctic=/data/arctic \
#       paths.datasets.hot3d=/data/hot3d_clips paths.datasets.hoi4d=/data/hoi4d \
#       hand_model.path=/models/mano backbone.path=/models/Wan2.1-VACE-1.3B-diffusers
# Everything is checked before the first stage runs (roots and their layouts, each phase's
# datasets, taps against the schedule, batches against the workers): a mistake is exit 2.
defaults:
  - override /dataset: paper          # EgoDex + ARCTIC + HOT3D + HOI4D, each its own source and grid
  - override /hand_model: mano
  - override /backbone: wan2_1_vace_1_3b   # 50 UniPC steps, shift 5; tap L15_s34 (τ ≈ 0.7)
  - override /finetune: paper         # Stage 1a on EgoDex 25k steps, Stage 1b on ARCTIC + HOT3D 10k steps
  - override /decoder: paper          # ~37 M parameters; 30k steps, global batch 16, AdamW 2e-4
  - override /ray: cluster            # join the running cluster (docs/cluster.md)

paths:
  runs: runs                          # the folder of the run trees (the ablations find this one there too)
  root: ${paths.runs}/vidihand_paper  # a folder on the driver: on a cluster of several nodes without a shared
                                      # file system give paths.root=s3://… (refused otherwise, docs/cluster.md)
data:                                 # the node-local feature cache of train_decoder and predict (docs/cluster.md)
  cache_dir: feature-cache            # relative: under each node's own scratch (storage.scratch_dir / VIDIHAND_SCRATCH)
  cache_limit_gb: 600                 # one tap of ARCTIC + HOT3D's train features (~0.49 TB, docs/reproducing.md "Disk")

# Datasets and their roles: which stage reads which dataset (conf/dataset/paper.yaml).
encode:
  splits: [train]                     # only what fine-tuning reads: HOI4D (all test) is never encoded
  kinds: [skeleton, mesh]             # skeleton for Stage 1a (EgoDex has joints only), mesh for 1b
  num_actors: 8                       # one VAE per GPU
  num_gpus: 1
finetune:
  enabled: true
  order: [joint, mesh]
  phases:
    joint:                            # Stage 1a: EgoDex alone (no MANO-annotated data mixed in)
      datasets: [egodex]
      dataset_weights: null
    mesh:                             # Stage 1b: from 1a, ARCTIC + HOT3D, segment-proportional weights
      datasets: [arctic, hot3d]
      dataset_weights: {arctic: 0.283, hot3d: 0.717}
      init_from: joint
  phase_workers:                      # the paper's GPUs per phase, batch 1 per GPU (global 32 and 8);
    joint: 32                         # fewer GPUs keep the global batch by gradient accumulation
    mesh: 8                           # (16 GPUs for 1a: 2 steps), which must divide it
  use_gpu: true
  strategy: ddp                       # the paper: DeepSpeed ZeRO stage 0, i.e. plain data parallel
extract:
  taps: [L15_s34]                     # DiT block 15 at step 34 of 50 (τ ≈ 0.7) of the Stage-1b backbone
  datasets: [arctic, hot3d, hoi4d]    # EgoDex is Stage 1a only: never extracted
  splits: null                        # train (the decoder) and test (evaluation) segments
  num_actors: 8                       # one backbone per GPU
  num_gpus: 1
decoder:
  tap: L15_s34
  train:
    split: train                      # ARCTIC + HOT3D train segments (HOI4D has none)
    dataset_weights: {arctic: 0.283, hot3d: 0.717}   # one dataset per batch (grids differ)
train_decoder:
  num_workers: 8                      # global batch 16 = 8 GPUs x 2 (the paper states no count; ours)
  use_gpu: true
predict:
  split: test
  datasets: [arctic, hot3d, hoi4d]    # every test dataset; HOI4D is the held-out one
  num_actors: 8
  num_gpus: 1
evaluate:
  split: test
  datasets: [arctic, hot3d, hoi4d]    # one block per dataset (metrics, per-side F1, the paper's rows) + pooled
