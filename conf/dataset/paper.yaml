# The paper's four datasets in one run tree, each keeping its own source, segment length,
# preprocessing and grid (docs/reproducing.md). Their roles are set by the stages that read
# them, not here (conf/experiment/vidihand_paper.yaml spells them out):
#   egodex  Stage 1a only (joint-skeleton overlays, train split); never feature-extracted
#   arctic  Stage 1b, decoder training (train split), test (our test = ARCTIC's val list)
#   hot3d   Stage 1b, decoder training (train split), test (a seeded 5% of the recordings)
#   hoi4d   test only: every segment is `test`, so no supervised stage ever draws one
# Roots: paths.datasets.{egodex,arctic,hot3d,hoi4d} (conf/paths/default.yaml).
defaults:
  - egodex@parts.egodex
  - arctic@parts.arctic
  - hot3d@parts.hot3d
  - hoi4d@parts.hoi4d
  - _self_
name: paper
source: null               # composed: decode plans every part with its own source
needs_hand_model: true
# Training stages draw each batch from one dataset with these probabilities (the paper's
# segment-proportional 0.283 / 0.717 of ARCTIC / HOT3D); datasets not named are never drawn, so
# the decoder never sees an EgoDex (not extracted anyway) or HOI4D (test only) segment.
sampling_weights:
  arctic: 0.283
  hot3d: 0.717
# Stored pixels and latents. A segment store has one frame codec for all its parts (this block's,
# not each part's own `storage`): JPEG q90 4:4:4 keeps ARCTIC / HOT3D / HOI4D frames at ~35 dB for
# extraction, and makes EgoDex ~13.3 MB of frames per 480x864 segment (~21 MB with its float16
# latents; docs/reproducing.md "Disk"). decode.codec={name:jpegxl,quality:80,effort:3} trades 2-3 dB
# on every dataset for ~3.8 MB.
storage:
  frames: {name: jpeg, quality: 90, subsampling: "444"}
  targets: {name: jpeg, quality: 90, subsampling: "444"}
  latents: float16
  shard_segments: 8           # decode: 8 segments per frames.zarr shard file and work item (EgoDex's ~0.91 M segments)
