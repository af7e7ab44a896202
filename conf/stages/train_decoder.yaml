# Ray Train (TorchTrainer, DDP: gloo on CPU, NCCL on GPUs).
num_workers: 1            # DDP ranks, or [min, max]: an elastic range (docs/cluster.md)
use_gpu: false
cpus_per_worker: 1
torch_threads: 1          # intra-op threads per rank on CPU
max_failures: 2           # Ray Train restarts of a fit whose worker or node died, from its last checkpoint (0: none)
