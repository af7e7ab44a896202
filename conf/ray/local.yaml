# A private local Ray instance on this machine (never one already running here, whatever
# RAY_ADDRESS says); every CPU unless num_cpus is set.
address: null          # e.g. auto or ray://host:10001 to join an existing cluster
num_cpus: null
num_gpus: null
max_retries: 3         # retries of a task whose worker died (transient failures)
log_to_driver: true
runtime_env: null
