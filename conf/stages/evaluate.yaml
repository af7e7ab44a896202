# Score a predictions `hands` table against ground truth (docs/evaluation.md).
# With explicit files it scores any method's table:
#   python -m pipeline run stage=evaluate evaluate.ground_truth=GT.parquet \
#     evaluate.predictions=PRED.parquet evaluate.cameras=CAMERAS.parquet hand_model.path=DIR evaluate.output=OUT
# Without them it scores the predict stage's output on `split`.
ground_truth: null
predictions: null
cameras: null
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
