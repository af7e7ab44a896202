# The embedded default: every stage, end to end, on a small dataset on a local Ray.
# Real runs swap groups, e.g.
#   dataset=arctic backbone=wan2_1_vace_1_3b decoder=paper hand_model=mano ray=cluster
defaults:
  - dataset: synthetic
  - hand_model: synthetic
  - backbone: tiny
  - decoder: tiny
  - ray: local
  - paths: default
  # Per-stage settings: conf/stages/NAME.yaml, merged under the key NAME.
  # (The folder is `stages/`, not `stage/`: `stage=NAME` on the command line picks what to run.)
  - stages@decode: decode
  - stages@render: render
  - stages@encode: encode
  - stages@finetune: finetune
  - finetune: tiny             # the fine-tune curriculum: tiny (demo) | paper
  - stages@extract: extract
  - stages@train_decoder: train_decoder
  - stages@predict: predict
  - stages@evaluate: evaluate
  - stages@export: export
  - stages@infer: infer
  - sweep: default             # multirun sweeps: sweep.max_concurrent (docs/sweeps.md)
  - report: default            # python -m pipeline report: the ablation tables
  - ablation: none             # one decoder component or loss term removed (conf/ablation/)
  - _self_
  # A complete recipe on top of everything above (conf/experiment/*.yaml, docs/reproducing.md):
  # experiment=vidihand_paper (the paper's main result), experiment=ablation_layer, … , experiment=demo.
  - experiment: null
  - override hydra/launcher: vidihand   # -m jobs run concurrently (hydra_plugins/vidihand_launcher); Hydra wants overrides last

stage: all                     # which stage to run: all (DAG order) or one name
force: false                   # true: rebuild artifacts whose provenance differs (deletes them)
allow_partial_upstream: false  # true: run a stage on the complete part of a partial upstream
lock_stale_after_s: 120        # a lock held from another host whose heartbeat is older is stale (>= 30);
                               # one held by a live process on this host never is
log_level: INFO
stop_after: null               # stage=all stops after this stage (e.g. extract: the shared upstream of a sweep)
data:                          # the node-local feature cache of train_decoder and predict (docs/object_storage.md)
  cache_dir: null              # a folder on each node's local disk, relative: under that node's scratch
                               # (e.g. feature-cache); null: shards are read in place
  cache_limit_gb: 100          # least recently used shards are evicted beyond this
  cache_prefetch: 2            # shards fetched at once, ahead of need
storage:                       # node-local scratch (docs/object_storage.md): staged inputs, outputs while they upload
  scratch_dir: null            # one folder for every node; null: each node's VIDIHAND_SCRATCH, else the system temp folder
  stage_limit_gb: null         # most one staged input may take; null: each node's VIDIHAND_STAGE_LIMIT_GB, else 50
  client:                      # how object stores are opened, over the environment (AWS_ENDPOINT_URL, AWS_REGION, ...)
    config:                    # the store's own keys; any other: +storage.client.config.KEY=VALUE. Never credentials
      endpoint: null           #   (refused: a config lands in Hydra's log folder): those come from the environment
      region: null             #   or the cloud's config files. null: the environment decides
    allow_http: null           # null: AWS_ALLOW_HTTP decides (true for a plain-http endpoint)
    max_retries: 4             # per request, with exponential backoff; then the request fails by name
    retry_timeout_s: 30        # all retries of one request together
    connect_timeout_s: 5

hydra:
  job:
    chdir: false               # relative paths mean what the user typed
  run:
    dir: ${log_root:${paths.root}}/logs/run-${now:%Y%m%d-%H%M%S}
  sweep:
    dir: ${log_root:${paths.root}}/logs/multirun-${now:%Y%m%d-%H%M%S}
    subdir: ${hydra.job.num}
