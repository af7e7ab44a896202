# EgoDex (joint-only labels): N.hdf5 + N.mp4 pairs under <root>/<part>/<task>/.
#   python -m pipeline run stage=decode dataset=egodex dataset.kwargs.root=/data/egodex
# The 21 OpenPose joints per hand come from the ARKit joint transforms (no MANO), so these
# segments give skeleton overlay targets only; every segment is `train` (Stage 1a).
name: egodex
source: vidihand.sources.egodex:EgoDexSource
kwargs:
  root: ???                   # folder holding part1/ ... part5/, test/, extra/
  dataset: ${..name}           # relative: stays right when this config is composed under another key
  parts: null                 # null: every part folder under root; or a list, e.g. [part1, part2]
  tasks: null                 # null: every task folder; or a list of task names, e.g. [basic_pick_place]
  split: train
  confidence_threshold: 0.1   # ARKit confidence at or above which a joint counts as tracked
  min_confident_joints: 11    # a hand is annotated in a frame when its wrist and >= this many of 21 are tracked
  camera_axes: opencv         # opencv (x right, y down, z forward) | arkit (x right, y up, z backward)
segment:
  num_frames: 81              # 4k+1
preprocess:
  height: 480
  pad_multiple: 16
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
