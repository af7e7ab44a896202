# Backbone activations at a set of taps (layer, step), all captured in one sampling pass.
taps: null               # null: backbone.default_taps; e.g. [L8_s34,L15_s34,L22_s34,L29_s34]; adding taps later computes only those
sampler:                 # null values: the backbone group's schedule (backbone.sampler)
  num_steps: null
  shift: null
  guidance_scale: null   # > 1 turns classifier-free guidance on (two calls per step)
  base_seed: null        # per-segment noise = SHA-256(base_seed, segment_id)
  conditioning_scale: null
dtype: float16           # storage dtype of the cache
codec: none              # none | zstd (activations compress poorly)
splits: null             # null: every segment; e.g. [train, test]
shard_segments: 8        # segments per feature shard file, per actor call and per completion record (a kill redoes
                         # at most this many per actor); an existing cache keeps the layout it was made with
datasets: null           # null: every dataset; e.g. [arctic, hot3d] (EgoDex is fine-tune only: not extracted)
vace_checkpoint: null    # overrides backbone.vace_checkpoint
num_actors: 2            # one backbone per actor: set to the number of GPUs on a cluster
num_cpus: 1
num_gpus: 0              # per actor; 1 on a GPU cluster
