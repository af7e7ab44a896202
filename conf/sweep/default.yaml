# Multirun sweeps (`python -m pipeline run -m KEY=a,b ...`): the jobs run at once on the Ray
# cluster, each as its own process with its own resources (docs/sweeps.md).
max_concurrent: null   # jobs at once; null: as many as the cluster's free CPUs and GPUs hold
poll_s: 1.0            # how often the progress display and {paths.root}/sweep.json are refreshed
