# Several datasets decoded into one segment store, each keeping its own source, segment
# length, preprocessing and grid (the paper's Stage-1b / Stage-2 training mix; all four of the
# paper's datasets with their roles: dataset=paper, experiment=vidihand_paper):
#   python -m pipeline run dataset=mix paths.datasets.arctic=/data/arctic \
#       paths.datasets.hot3d=/data/hot3d_clips hand_model=mano hand_model.path=/models/mano
# Training stages draw each batch from one dataset with these probabilities (the paper's
# segment-proportional 0.283 / 0.717); null = every segment once per epoch.
defaults:
  - arctic@parts.arctic
  - hot3d@parts.hot3d
  - _self_
name: mix
source: null               # composed: decode plans every part with its own source
needs_hand_model: true
sampling_weights:
  arctic: 0.283
  hot3d: 0.717
# How the pixels and latents of this dataset are stored (cache_schema/codecs.py, docs/architecture.md
# §2.4): JPEG q90 4:4:4 per frame is ~6.6x smaller than lossless at ~35 dB PSNR on real-size
# segments, encodes ~150 and decodes ~190 frames/s per core (benchmarks/storage.py); float16 latents
# halve the cache for a ~4e-6 relative change of the fine-tune loss. decode.codec / render.codec /
# encode.dtype override these; `lossless` / float32 restore the exact stores.
storage:
  frames: {name: jpeg, quality: 90, subsampling: "444"}
  targets: {name: jpeg, quality: 90, subsampling: "444"}
  latents: float16
  shard_segments: 8           # decode: 8 segments per frames.zarr shard file and work item (~0.6 GB buffered)
