# A private local Ray instance on this machine (never one already running here, whatever
# RAY_ADDRESS says); every CPU unless num_cpus is set.
address: null          # e.g. auto or ray://host:10001 to join an existing cluster
num_cpus: null
num_gpus: null
max_resources: null    # what an autoscaler may grow the cluster to, e.g. {GPU: 32, CPU: 512}: the resource check's
                       # ceiling (docs/cluster.md "Checked before any work"); null: the live cluster only
max_retries: 3         # resubmissions of an item whose node was lost (transient)
oom_retries: 1         # ... of one killed by Ray's memory monitor
crash_retries: 0       # ... of one whose process crashed on a live node (deterministic: not retried)
log_to_driver: true
runtime_env: null
