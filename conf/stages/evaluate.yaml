# Score a predictions `hands` table against ground truth (docs/evaluation.md).
# With explicit files it scores any method's table:
#   python -m pipeline run stage=evaluate evaluate.ground_truth=GT.parquet \
#     evaluate.predictions=PRED.parquet evaluate.cameras=CAMERAS.parquet hand_model.path=DIR evaluate.output=OUT
# Without them it scores the predict stage's output on `split`.
ground_truth: null
predictions: null
cameras: null
camera_poses: null    # with explicit tables: a camera_poses table (a segment store's camera_poses.parquet) for
                      # W-MPJPE / WA-MPJPE; null: the one beside evaluate.ground_truth when that is a store's
                      # hands.parquet, else none (the world-frame metrics are then null, and say why)
output: null          # default: ${paths.root}/evaluation/${decoder.tap}
split: null           # null: test for this run's predictions, every segment of evaluate.cameras for explicit
                      # tables; e.g. test: score only that split (the segment store's tables hold every split)
datasets: null        # e.g. [arctic, hot3d]: score only these; a run over several datasets (dataset=mix)
                      # writes one block per dataset (metrics, per-side F1, the paper's rows) + the pooled one
method_name: ViDiHand (ours)
dataset_name: null    # default: ${dataset.name}; arctic/hot3d/hoi4d add the paper's published rows
timeline_segments: 4
compare: {}          # other methods' hands tables to score beside ours: {name: PRED.parquet}
                      # -> OUT/comparison.md + comparison.json (main metrics, per-side F1, co-predicted pairs)
# Looking at the hands (docs/evaluation.md, "Looking at the hands"):
qualitative:          # panels -> OUT/qualitative/NN_SEGMENT_fFRAME.png + contact_sheet.png, listed in report.md
  count: 4            # frames drawn, by the stated rule (most ground-truth hands ours detects and a compared
                      # method misses, spread over segments); 0: no panels
  frames: null        # or exactly these, as SEGMENT:FRAME, e.g. [arctic/s01_box_grab_01/000000:40]
  cell_height: 240    # pixels of one cell (a panel is 5 cells high, one column per method)
recording: false      # true: OUT/recording.rrd, a 3D recording of the split for the Rerun viewer
                      # (rerun OUT/recording.rrd; needs pip install 'vidihand[viewer]')
recording_segments: null  # null: every scored segment in the recording; or [SEGMENT, ...]
