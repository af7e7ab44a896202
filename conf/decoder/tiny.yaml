# A CPU-sized decoder of the paper's structure, trained briefly: the embedded default.
preset: tiny
tap: ${backbone.default_taps[0]}   # which cached tap to decode (must be in extract.taps)
model:                    # DecoderConfig overrides (vidihand/decoder/config.py); in_channels comes from the cache
  max_grid_hw: [16, 16]
  max_latent_frames: 21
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
  log_every: 10
  seed: 0
  split: train
  dataset_weights: null   # null: every segment once per epoch; {arctic: 0.283, hot3d: 0.717} for a mix
  loader_workers: 0
  losses: {}              # LossConfig overrides, e.g. {disable: [acc]} for the loss ablation
