# @package _global_
# What `make demo` runs: every stage on the CPU on the embedded synthetic dataset with tiny
# models (docs/running.md "The embedded default"). The defaults of conf/config.yaml, spelled out
# so that the demo is one recipe among the others:
#   python -m pipeline run experiment=demo
defaults:
  - override /dataset: synthetic      # 24 generated sequences -> 48 segments of 17 frames, 160x128
  - override /hand_model: synthetic   # a synthetic MANO pair written under paths.root on first use
  - override /backbone: tiny          # random-init Wan2.1-VACE of the real depth, hidden 32, 10 steps
  - override /finetune: tiny          # 6 steps per phase (joint, then mesh) on every dataset of the run
  - override /decoder: tiny           # a tiny decoder, 300 steps; tap L15_s7 (τ = 0.7 at 10 steps)
  - override /ray: local              # a private local Ray on this machine

paths:
  root: runs/${dataset.name}          # runs/synthetic
