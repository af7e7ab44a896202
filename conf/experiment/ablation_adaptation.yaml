# @package _global_
# Tab. "Backbone adaptation ablation" (README / docs/reproducing.md): the same decoder on features of
# differently adapted backbones, same protocol as the other ablations: decoder trained on ARCTIC
# alone, scored on the ARCTIC test split. One sweep, one job per row (conf/ablation/adaptation/*.yaml),
# each row in its own run tree; "Joint+Mesh overlay" is the main run's Stage 1b (ablation_layer's tree):
#   python -m pipeline run -m experiment=ablation_adaptation paths.datasets.arctic=/data/arctic \
#       paths.datasets.hot3d=/data/hot3d_clips hand_model.path=/models/mano \
#       backbone.path=/models/Wan2.1-VACE-1.3B-diffusers
# (HOT3D is read by the "Mesh overlay" row only: its Stage 1b trains on ARCTIC + HOT3D.) The
# "DINOv3" row is not in the sweep: backbone=dinov3_h_plus is refused (exit 2) naming what is
# missing, the DINOv3-H+ weights and a patch-feature extractor for them.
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
      +ablation/adaptation: random_init,pretrained_t2v,pretrained_vace,mesh_overlay,joint_mesh
