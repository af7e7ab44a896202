# HOT3D-Clips (Aria RGB): the Hugging Face webdataset tars, read in place (no unpacking).
#   python -m pipeline run stage=decode dataset=hot3d paths.datasets.hot3d=/data/hot3d \
#       hand_model=mano hand_model.path=/data/mano/models
# Frames: FISHEYE624 → linear pinhole (fisheye focal length, centred principal point), turned
# upright, 1408×1408 → 480×480 (fx ≈ 207.8). Split: a seeded 5% of the labelled recordings is `test`.
name: hot3d
source: vidihand.sources.hot3d:Hot3dClipsSource
needs_hand_model: true        # decode writes/checks the hand model (MANO files, PCA basis)
root: ${paths.datasets.hot3d}   # set paths.datasets.hot3d=DIR (conf/paths/default.yaml)
kwargs:
  root: ${..root}             # relative: stays right when composed under dataset.parts
  hand_model_path: ${hand_model.path}
  dataset: ${..name}           # relative: stays right when this config is composed under another key
  subsets: [train_aria]       # folders under root to read (official test clips have no hands)
  stream: "214-1"             # Aria RGB
  test_fraction: 0.05         # share of labelled recordings held out as our test split (paper: 5% of the sequences)
  split_seed: 0
  split_by: recording         # recording (all clips of one recording on one side; id from root/clip_definitions.json
                              # or each clip's info.json, else the clip alone, with a warning) | clip
  focal_scale: 1.0            # pinhole focal = fisheye focal x this
  principal_point: image_center   # image_center ((W-1)/2, (H-1)/2) | calibration (the fisheye's c)
  upright: true               # turn frames 90° clockwise (sensor images are stored on their side)
  fps: 30.0
  clips: null                 # null: every clip-*.tar; or a list of names, e.g. [clip-001849]
segment:
  num_frames: 81              # 4k+1; a 150-frame clip gives one segment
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
