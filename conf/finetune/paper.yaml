# The paper's curriculum (supplementary "Two-Stage Training Pipeline"). Both phases: AdamW lr 1e-4,
# cosine schedule with a 500-step linear warmup, bf16 mixed precision; the global batch is the
# paper's (1a: 32 GPUs x 1 = 32, 1b: 8 GPUs x 1 = 8, tex:1094-1098), one clip per GPU and forward
# pass (micro_batch: 1), so on fewer GPUs gradient accumulation makes up the rest (16 GPUs: 2 steps).
# Each phase runs on its own resources, in one run tree, at different times: workers and GPUs are
# not part of a phase's provenance, so a 1a finished on 32 GPUs is reused by a 1b started later on 8
# (on a run tree whose datasets feed both phases, EgoDex and ARCTIC + HOT3D: experiment=vidihand_paper,
# docs/reproducing.md; a run
# that lacks a phase's datasets is refused before any stage runs, e.g. ARCTIC alone: docs/datasets.md):
#   python -m pipeline run stage=finetune finetune=paper finetune.use_gpu=true finetune.order=[joint] finetune.num_workers=32
#   python -m pipeline run stage=finetune finetune=paper finetune.use_gpu=true finetune.num_workers=8
# (or in one command: finetune.phase_workers.joint=32 finetune.phase_workers.mesh=8). 1b can also
# start from a 1a trained elsewhere: finetune.phases.mesh.init_from=/path/to/vace.safetensors (its
# hash is recorded in the phase's provenance).
phases:
  joint:                  # Stage 1a: EgoDex joint-skeleton overlays, 25k steps (32 GPUs)
    kind: skeleton
    steps: 25000
    batch_size: 32        # global
    grad_accum: null      # derived from micro_batch and the worker count
    micro_batch: 1        # one clip per GPU and forward pass
    lr: 1.0e-4
    weight_decay: 0.01    # not stated in the paper; the AdamW default
    warmup_steps: 500
    grad_clip: 1.0
    checkpoint_every: 500
    checkpoint_every_s: null   # also checkpoint once this many seconds passed (not provenance)
    log_every: 10
    seed: 0
    split: train
    datasets: [egodex]
    dataset_weights: null
    timestep_scheme: shifted_grid
    shift: 5.0
    loss_weighting: wan
    init_from: null
  mesh:                   # Stage 1b: ARCTIC + HOT3D mesh overlays, 10k steps from 1a (8 GPUs)
    kind: mesh
    steps: 10000
    batch_size: 8         # global
    grad_accum: null
    micro_batch: 1
    lr: 1.0e-4
    weight_decay: 0.01
    warmup_steps: 500
    grad_clip: 1.0
    checkpoint_every: 500
    checkpoint_every_s: null   # also checkpoint once this many seconds passed (not provenance)
    log_every: 10
    seed: 1
    split: train
    datasets: [arctic, hot3d]
    dataset_weights: {arctic: 0.283, hot3d: 0.717}  # segment-proportional weights of the paper
    timestep_scheme: shifted_grid
    shift: 5.0
    loss_weighting: wan
    init_from: joint       # an earlier phase, or a VACE-branch .safetensors file
