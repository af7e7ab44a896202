# Your own footage: video files (mp4/avi/mov/mkv) and/or folders of JPEG/PNG frames.
#   python -m pipeline run stage=decode dataset=video dataset.kwargs.inputs=[clips/] dataset.kwargs.hfov_deg=90
name: video
source: vidihand.sources.video:VideoSource
kwargs:
  inputs: ???          # list of files or folders
  dataset: ${..name}   # relative: stays right when composed under dataset.parts
  split: test
  hfov_deg: null       # used when a sequence has no sidecar intrinsics JSON
  frames_fps: 30.0     # frame rate assumed for folders of frames
segment:
  num_frames: 81       # 4k+1
preprocess:
  height: 480
  pad_multiple: 16
# Stored pixels and latents: lossless frames and targets, float32 latents (the exact stores: tiny
# clips, where bytes do not matter and tests compare pixels). For real-size footage pass
# decode.codec={name:jpeg,quality:90} (see conf/dataset/arctic.yaml `storage`).
storage:
  frames: lossless
  targets: lossless
  latents: float32
