num_cpus: 1                  # per task
num_gpus: 0
max_segments_per_item: 64    # long videos are split into items of at most this many segments
# How a rerun tells replaced footage apart: sample = size, mtime and a hash of 3 MiB per file (the
# first and last file of a frame folder); full = a hash of every byte (reads all inputs at plan time).
input_hash: sample
# How frames.zarr stores a frame (cache_schema/codecs.py): null = the dataset's `storage.frames`
# default (conf/dataset/*.yaml), else e.g. {name: jpeg, quality: 90, subsampling: "444"},
# {name: jpegxl, quality: 90, effort: 3} or lossless. Part of the store's provenance.
codec: null
# Segments per shard file of frames.zarr (k): 1 = one shard file per segment, one item per run of
# at most max_segments_per_item segments of a sequence. k > 1: an item is one shard of at most k
# segments (long sequences cut into k, consecutive short ones grouped), written in one zarr write
# (the worker buffers k decoded segments: k x 78 MB at 480x672, lossless in memory whatever the
# codec), so a run makes ~N/k frame files; encode follows it (one latent shard file per k
# segments per array). null = the dataset's `storage.shard_segments`, else 1.
shard_segments: null
