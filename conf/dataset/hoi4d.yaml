# HOI4D, held out: test split only (vidihand/sources/hoi4d.py):
#   python -m pipeline run stage=decode dataset=hoi4d paths.datasets.hoi4d=/data/hoi4d hand_model=mano hand_model.path=/data/mano
# align_rgb/image.mp4 at 15 fps, 1920x1080 -> height 480 (width padded to 864 for the backbone;
# metrics use the unpadded width); MANO hand poses (flat_hand_mean=True, camera frame) from the
# per-frame right- and left-hand pickles; intrinsics from camera_params/<camera>/intrin.npy.
name: hoi4d
source: vidihand.sources.hoi4d:HOI4DSource
needs_hand_model: true      # decode checks the MANO files and records their hash
root: ${paths.datasets.hoi4d}   # set paths.datasets.hoi4d=DIR (conf/paths/default.yaml)
kwargs:
  root: ${..root}             # relative: stays right when composed under dataset.parts (mix)
  hand_model_path: ${hand_model.path}
  fps: 15.0
  split: test               # test: held out (main tables) | seeded: test_fraction of the sequences is test,
                            # the rest train (the in-domain capacity table) | train
  test_fraction: 0.2        # split=seeded only; the paper does not state the in-domain share (our choice)
  split_seed: 0
  sequences_file: null      # optional list of sequences (one per line); default: every sequence with hand poses
  exclude: []               # sequences to leave out (e.g. ones with damaged pose pickles)
  wrist_without_left_fix: true  # J0(beta) of the left hand as manopth computes it (no shapedirs fix)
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
