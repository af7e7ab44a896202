# Join a running Ray cluster (start it with `ray start --head` and `ray start --address=...`).
address: auto
num_cpus: null
num_gpus: null
max_resources: null    # what an autoscaler may grow the cluster to, e.g. {GPU: 32, CPU: 512}: the resource check's
                       # ceiling (docs/cluster.md "Checked before any work"); null: the live cluster only
max_retries: 3         # resubmissions of an item whose node was lost (transient)
oom_retries: 1         # ... of one killed by Ray's memory monitor
crash_retries: 0       # ... of one whose process crashed on a live node (deterministic: not retried)
log_to_driver: true
runtime_env: null      # e.g. {working_dir: .} when the nodes do not share this checkout
