# @package _global_
# Tab. "Loss-term ablation on ARCTIC" (supplementary; README / docs/reproducing.md): each row drops
# one loss term of the full objective (term names: docs/paper_map.md §3), same features and protocol
# as the other ablations: decoder trained on ARCTIC alone, scored on the ARCTIC test split. One
# sweep, one job per row (conf/ablation/*.yaml, `none` the full design), each row in its own run tree
# (the sweep builds their shared upstream once and points the others at it):
#   python -m pipeline run -m experiment=ablation_loss paths.datasets.arctic=/data/arctic \
#       hand_model.path=/models/mano backbone.path=/models/Wan2.1-VACE-1.3B-diffusers
defaults:
  - override /dataset: arctic
  - override /hand_model: mano
  - override /backbone: wan2_1_vace_1_3b
  - override /decoder: paper
  - override /ray: cluster

paths:
  runs: runs                          # the folder of the run trees: paths.runs=s3://lab/vidihand moves all of them
  root: ${paths.runs}/ablation_arctic_${ablation_name}   # a run tree per row (a decoder folder holds one configuration); the sweep shares their upstream (upstream.json)
  main_root: ${paths.runs}/vidihand_paper   # the main run's tree (experiment=vidihand_paper): its Stage 1b is read here
finetune:
  enabled: false                      # the backbone is the main run's Stage 1b, not trained again here
extract:
  # The main run's final Stage-1b VACE branch, in its tree wherever that is (paths.main_root).
  vace_checkpoint: ${paths.main_root}/finetune/mesh/vace.safetensors
  taps: [L15_s34]
  num_actors: 8
  num_gpus: 1
decoder:
  tap: L15_s34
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
      ablation: none,no_geodesic,no_joints3d,no_reproj,no_acc,no_shape_con
