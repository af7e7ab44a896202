# Fine-tune only the VACE branch on hand-overlay targets (paper Stage 1a/1b), on Ray Train.
# The phases themselves come from the `finetune` group: finetune=tiny (the demo, default) or
# finetune=paper (EgoDex joint overlays 25k steps, then ARCTIC+HOT3D mesh overlays 10k steps).
enabled: true            # false: no encode/finetune; extract uses backbone.vace_checkpoint (or none) as is
order: [joint, mesh]     # curriculum order; a phase's init_from names the phase it continues
num_workers: 1           # DDP ranks (paper: 32 GPUs for 1a, 8 for 1b, batch 1 per GPU), or [min, max]
                         # (elastic, docs/cluster.md); not provenance
phase_workers:           # per-phase worker counts or [min, max] (paper: joint 32, mesh 8); null: num_workers
  joint: null
  mesh: null
use_gpu: false
cpus_per_worker: 1
torch_threads: 1         # intra-op threads per rank on CPU
strategy: ddp            # ddp | fsdp (GPUs only: shards base + VACE weights, grads and AdamW state per block)
precision: auto          # auto = bf16 autocast on GPUs, fp32 on CPU | bf16 | fp32 (master weights stay fp32)
gradient_checkpointing: auto  # auto = on with GPUs | true | false
max_failures: 2           # Ray Train restarts of a phase whose worker or node died, from its last checkpoint (0: none)
