# ARCTIC, egocentric view 0, read from the unpacked release (vidihand/sources/arctic.py):
#   python -m pipeline run stage=decode dataset=arctic paths.datasets.arctic=/data/arctic hand_model=mano hand_model.path=/data/mano
# Frames are undistorted (8-coefficient rational model) to the pinhole camera with ARCTIC's K and
# resized 2800x2000 -> 672x480 (fx ~ 579.4). Our `test` split is the official val list (the official
# test subject s03 is withheld by ARCTIC); `train` is the official train list.
name: arctic
source: vidihand.sources.arctic:ArcticSource
needs_hand_model: true      # decode checks the MANO files and records their hash
root: ${paths.datasets.arctic}   # set paths.datasets.arctic=DIR (conf/paths/default.yaml)
kwargs:
  root: ${..root}             # relative: stays right when composed under dataset.parts (mix)
  hand_model_path: ${hand_model.path}
  protocol: p2              # splits_json/protocol_p2.json (egocentric protocol)
  view: 0                   # egocentric camera
  fps: 30.0                 # not stated in the ARCTIC release; 30 per the paper's dataset table
  trim_frames: 10           # ARCTIC's split builder drops the first/last 10 images (often black)
  splits: null              # e.g. [test] to decode only our test split
  subjects: null            # e.g. [s05]
  wrist_without_left_fix: true  # J0(beta) of the left hand as ARCTIC's own smplx layer computes it
segment:
  num_frames: 81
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
  shard_segments: 1           # one item per sequence: a bad sequence fails alone, named by its id (a few k segments: file counts are no concern; EgoDex takes 8)
