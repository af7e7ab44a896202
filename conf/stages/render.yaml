kinds: [skeleton, mesh]   # overlay targets to draw (docs/architecture.md §2)
alpha: 0.6                # overlay opacity
num_cpus: 1
num_gpus: 0
