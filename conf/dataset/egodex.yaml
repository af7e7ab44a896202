# EgoDex (joint-only labels): N.hdf5 + N.mp4 pairs under <root>/<part>/<task>/.
#   python -m pipeline run stage=decode dataset=egodex paths.datasets.egodex=/data/egodex
# The 21 OpenPose joints per hand come from the ARKit joint transforms (no MANO), so these
# segments give skeleton overlay targets only; every segment is `train` (Stage 1a).
name: egodex
source: vidihand.sources.egodex:EgoDexSource
root: ${paths.datasets.egodex}   # set paths.datasets.egodex=DIR (conf/paths/default.yaml)
kwargs:
  root: ${..root}             # relative: stays right when composed under dataset.parts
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
# §2.4). EgoDex is Stage 1a only (never feature-extracted) and is ~0.91 M segments, so its frames
# take JPEG XL q80 (~3.8 MB per 480x864 segment, ~31.6 dB PSNR, ~25 frames/s per core each way),
# which with float16 control + skeleton latents (~7.5 MB) and in-memory targets keeps Stage 1a at
# ~11.3 MB per segment, under the 12 MB budget; JPEG q90 4:4:4 (~35 dB) would be ~21 MB
# (benchmarks/storage.py). Measured with the tiny models on the CPU: re-measure the latent error
# with the real VAE. decode.codec / render.codec / encode.dtype override these; `lossless` /
# float32 restore the exact stores.
storage:
  frames: {name: jpegxl, quality: 80, effort: 3}
  targets: {name: jpeg, quality: 90, subsampling: "444"}
  latents: float16
  shard_segments: 8           # decode: 8 segments per frames.zarr shard file and work item (~0.6 GB buffered)
