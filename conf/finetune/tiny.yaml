# The embedded demo's curriculum: a few steps of each phase on the synthetic data. Same
# objective and schedule shape as the paper; lr raised and warmup shortened so a handful of
# steps on the tiny random model visibly lowers the loss.
phases:
  joint:                  # Stage 1a: joint-skeleton overlays
    kind: skeleton
    steps: 6
    batch_size: 1         # global: per worker batch_size / (workers x grad_accum)
    grad_accum: null      # null: derived from micro_batch, else 1
    micro_batch: null
    lr: 1.0e-3
    weight_decay: 0.01
    warmup_steps: 1
    grad_clip: 1.0
    checkpoint_every: 3
    checkpoint_every_s: null   # also checkpoint once this many seconds passed (not provenance)
    log_every: 1
    seed: 0
    split: train
    datasets: null        # every dataset in the latent cache
    dataset_weights: null # segment-proportional
    timestep_scheme: shifted_grid
    shift: 5.0
    loss_weighting: wan
    init_from: null       # the backbone's own VACE branch
  mesh:                   # Stage 1b: MANO mesh overlays, from the finished joint phase
    kind: mesh
    steps: 6
    batch_size: 1         # global: per worker batch_size / (workers x grad_accum)
    grad_accum: null      # null: derived from micro_batch, else 1
    micro_batch: null
    lr: 1.0e-3
    weight_decay: 0.01
    warmup_steps: 1
    grad_clip: 1.0
    checkpoint_every: 3
    checkpoint_every_s: null   # also checkpoint once this many seconds passed (not provenance)
    log_every: 1
    seed: 1
    split: train
    datasets: null
    dataset_weights: null
    timestep_scheme: shifted_grid
    shift: 5.0
    loss_weighting: wan
    init_from: joint
