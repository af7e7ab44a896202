# The paper's decoder (~37 M parameters at C=1536) and its Stage-2 schedule:
# AdamW lr 2e-4, 30k steps, batch 16, cosine with 200 warmup steps.
preset: paper
tap: ${backbone.default_taps[0]}
model: {}                 # e.g. {ray_pe: false} / {heatmap_branch: false} / {fusion: false} / {mixed_projection: false}
train:
  steps: 30000
  batch_size: 16            # global: per worker batch_size / (train_decoder.num_workers x grad_accum)
  grad_accum: null        # null: derived from micro_batch, else 1
  micro_batch: null       # segments per worker and forward pass
  lr: 2.0e-4
  weight_decay: 0.01
  warmup_steps: 200
  grad_clip: 1.0
  checkpoint_every: 1000
  log_every: 50
  seed: 0
  split: train
  dataset_weights: null
  loader_workers: 4
  losses: {}
