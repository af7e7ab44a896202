# VAE latents of the input clips (VACE context) and of their overlay targets, for fine-tuning.
kinds: [skeleton, mesh]  # overlay targets to encode (those the labels allow: mesh needs MANO vertices)
splits: [train]          # fine-tuning never sees test segments (HOI4D-style held-out sets have none)
# Where the overlay targets come from: render = drawn in memory from the ground truth by the
# encode actor (the same pixels as a lossless targets/ store, no targets/ store written or read;
# stage=all then skips render) | store = read targets/{kind} as stage=render wrote them.
targets: render
# Storage dtype: float32 | float16 | bfloat16 (stored as uint16 bit patterns, read back as float32);
# null = the dataset's `storage.latents` default (float16 for the real datasets, float32 for the
# synthetic demo). Measured on the tiny model (tests/test_codecs.py): the flow-matching loss at fixed
# sigmas and noise moves by at most 4.4e-6 relative with float16 and 3.1e-5 with bfloat16 against
# float32. The latents are normalised (about N(0, 1)), well inside float16's range, so float16's
# 10 mantissa bits beat bfloat16's 7 at the same size.
dtype: null
num_actors: 1            # one VAE per actor
num_cpus: 1
num_gpus: 0              # per actor; 1 on a GPU cluster
