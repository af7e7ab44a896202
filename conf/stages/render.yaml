kinds: [skeleton, mesh]   # overlay targets to draw (docs/architecture.md §2)
alpha: 0.6                # overlay opacity
num_cpus: 1
num_gpus: 0
# How targets/{kind}/frames.zarr stores a frame: null = the dataset's `storage.targets` default
# (see conf/stages/decode.yaml `codec`). Part of the targets' provenance.
codec: null
