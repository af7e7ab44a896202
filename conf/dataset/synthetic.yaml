# The embedded default: procedural egocentric clips of 0–2 synthetic MANO hands with
# occluders, lighting changes and hands entering/leaving the frame (vidihand/sources/synthetic.py).
name: synthetic
source: vidihand.sources.synthetic:SyntheticSource
needs_hand_model: true      # decode writes/uses the hand_model folder
kwargs:
  hand_model_path: ${hand_model.path}
  num_sequences: 24
  frames_per_sequence: 34
  width: 160
  height: 128
  fps: 30.0
  seed: 0
  test_fraction: 0.25
segment:
  num_frames: 17
preprocess:
  height: 128
  pad_multiple: 16
# Stored pixels and latents: lossless frames and targets, float32 latents (the exact stores: tiny
# clips, where bytes do not matter and tests compare pixels). For real-size footage pass
# decode.codec={name:jpeg,quality:90} (see conf/dataset/arctic.yaml `storage`).
storage:
  frames: lossless
  targets: lossless
  latents: float32
