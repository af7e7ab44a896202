num_cpus: 1                  # per task
num_gpus: 0
max_segments_per_item: 64    # long videos are split into items of at most this many segments
# How frames.zarr stores a frame (cache_schema/codecs.py): null = the dataset's `storage.frames`
# default (conf/dataset/*.yaml), else e.g. {name: jpeg, quality: 90, subsampling: "444"},
# {name: jpegxl, quality: 90, effort: 3} or lossless. Part of the store's provenance.
codec: null
