"""Training checkpoints (docs/architecture.md §2.2): the file names every training artifact shares.

```
{artifact}/checkpoints/
  step_0000300/
    model.safetensors | vace.safetensors   weights (the whole decoder | the VACE branch only)
    state.json                             step, data position, config hash, ...
    optimizer.pt                           optimizer, LR schedule (and RNG) states; weights_only=True
  latest                                   the name of the newest complete step folder
```

A step folder is written under a temporary name and renamed, then `latest` is replaced, so a
kill at any moment leaves the previous checkpoint whole (vidihand/training/checkpoint.py).
"""

from __future__ import annotations

CHECKPOINTS = "checkpoints"
LATEST = "latest"
STATE_FILE = "state.json"
OPTIM_FILE = "optimizer.pt"
MODEL_FILE = "model.safetensors"  # decoder weights
VACE_FILE = "vace.safetensors"  # fine-tuned VACE branch (also the finished phase's published file)


def step_folder_name(step: int) -> str:
    return f"step_{step:07d}"
