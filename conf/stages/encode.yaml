# VAE latents of the input clips (VACE context) and of their overlay targets, for fine-tuning.
kinds: [skeleton, mesh]  # overlay targets to encode (those the labels allow: mesh needs MANO vertices)
splits: [train]          # fine-tuning never sees test segments (HOI4D-style held-out sets have none)
# Where the overlay targets come from: render = drawn in memory from the ground truth by the
# encode actor (the same pixels as a lossless targets/ store, no targets/ store written or read;
# stage=all then skips render) | store = read targets/{kind} as stage=render wrote them.
targets: render
# Storage dtype: float32 | float16 | bfloat16 (stored as uint16 bit patterns, read back as float32).
# float16 halves the cache; its flow-matching loss differs from float32's by ~1e-6 relative on the
# tiny model (tests/test_encode_stage.py measures it), far below the loss's step-to-step noise.
dtype: float32
num_actors: 1            # one VAE per actor
num_cpus: 1
num_gpus: 0              # per actor; 1 on a GPU cluster
