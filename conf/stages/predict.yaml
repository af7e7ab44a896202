split: test        # which split's features to decode
datasets: null     # null: every dataset in the cache; e.g. [arctic] (the cameras table names each segment's)
num_actors: 1      # one decoder per actor
num_cpus: 1
num_gpus: 0
