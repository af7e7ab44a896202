# A CPU-sized decoder of the paper's structure, trained briefly: the embedded default.
preset: tiny
tap: ${backbone.default_taps[0]}   # which cached tap to decode (must be in extract.taps)
model:                    # DecoderConfig overrides (vidihand/decoder/config.py); in_channels comes from the cache
  max_grid_hw: [16, 16]
  max_latent_frames: 21
  # The decoder-component ablations (paper Tab. "Decoder-component ablation"), spelled out at
  # their defaults so that `decoder.model.ray_pe=false` works without Hydra's `+`; at these
  # values they are left out of the decoder's provenance (stages/train_decoder.py).
  ray_pe: true              # false: w/o ray-space PE
  heatmap_branch: true      # false: w/o Joint-Heatmap Branch (direct 2D regression)
  fusion: true              # false: w/o Hand-Joint Fusion
  mixed_projection: true    # false: w/o Mixed-Projection solve (free t_xy regression)
  anchor_offset_rate: frame # latent: h_off per latent frame, then interpolated (the paper: per video frame)
train:
  steps: 300
  batch_size: 8            # global: per worker batch_size / (train_decoder.num_workers x grad_accum)
  grad_accum: null        # null: derived from micro_batch, else 1
  micro_batch: null       # segments per worker and forward pass
  lr: 1.0e-3
  weight_decay: 0.01
  warmup_steps: 20
  grad_clip: 1.0
  checkpoint_every: 100
  checkpoint_every_s: null   # also checkpoint once this many seconds passed (not provenance)
  log_every: 10
  seed: 0
  split: train
  dataset_weights: null   # null: every segment once per epoch; {arctic: 0.283, hot3d: 0.717} for a mix
  loader_workers: 0
  losses:                 # LossConfig overrides (vidihand/decoder/losses.py); others with +, e.g. +decoder.train.losses.weights.acc=0.5
    # The loss ablations, at their defaults (plain `decoder.train.losses.disable=[acc]` works;
    # at these values they are left out of the provenance). Term names: docs/paper_map.md §3.
    disable: []             # terms dropped from the total, e.g. [acc] or [joints3d]
    rotation_loss: geodesic # mse: the paper's "w/o geodesic" row
