# @package _global_
# Tab. "Denoising step ablation" (README / docs/reproducing.md): the normalised denoising step
# τ ≈ 0.3 / 0.5 / 0.7 / 0.9 (steps 15 / 25 / 34 / 45 of 50) at L15, one decoder per step. The
# paper's ablation protocol: the Stage-1b VACE backbone of the main run (experiment=vidihand_paper
# must have finished its Stage 1b), the decoder trained on ARCTIC alone and scored on the ARCTIC
# test split. One sweep, one job per row:
#   python -m pipeline run -m experiment=ablation_step paths.datasets.arctic=/data/arctic \
#       hand_model.path=/models/mano backbone.path=/models/Wan2.1-VACE-1.3B-diffusers
# The first job extracts all four taps in one sampling pass per segment, the others find them
# cached; each job trains, predicts, evaluates and exports its own tap. The run tree is shared
# with experiment=ablation_layer (same features, L15_s34's decoder trained once for both).
defaults:
  - override /dataset: arctic
  - override /hand_model: mano
  - override /backbone: wan2_1_vace_1_3b
  - override /decoder: paper
  - override /ray: cluster

paths:
  runs: runs                          # the folder of the run trees: paths.runs=s3://lab/vidihand moves all of them
  root: ${paths.runs}/ablation_arctic
  main_root: ${paths.runs}/vidihand_paper   # the main run's tree (experiment=vidihand_paper): its Stage 1b is read here
finetune:
  enabled: false                      # the backbone is the main run's Stage 1b, not trained again here
extract:
  # The main run's final Stage-1b VACE branch, in its tree wherever that is (paths.main_root).
  vace_checkpoint: ${paths.main_root}/finetune/mesh/vace.safetensors
  taps: [L15_s15, L15_s25, L15_s34, L15_s45]
  num_actors: 8
  num_gpus: 1
decoder:
  tap: L15_s34                        # the sweep below sets it per job
  train:
    dataset_weights: {arctic: 1.0}    # the ablations' decoder sees ARCTIC alone (every ablation preset alike)
train_decoder:
  num_workers: 8
  use_gpu: true
predict:
  datasets: [arctic]
  num_actors: 8
  num_gpus: 1
evaluate:
  datasets: [arctic]                  # the ARCTIC test set

data:                                 # the node-local feature cache of train_decoder and predict (docs/cluster.md)
  cache_dir: feature-cache            # relative: under each node's own scratch (storage.scratch_dir / VIDIHAND_SCRATCH)
  cache_limit_gb: 250                 # one tap of ARCTIC's features, train + test (~198 GB, docs/reproducing.md "Disk")

hydra:
  sweeper:
    params:
      decoder.tap: L15_s15,L15_s25,L15_s34,L15_s45   # Tab. rows τ ≈ 0.3, 0.5, 0.7 (selected), 0.9
