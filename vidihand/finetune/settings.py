"""The settings of one fine-tuning phase (the paper's Stage 1a or 1b).

`PhaseSettings.to_dict()` is part of the phase's provenance (stages/finetune.py), which is hashed
with sorted keys (cache_schema/artifact.py: stable_hash): renaming a field or changing a default
changes every fine-tune artifact's identity.
"""

from __future__ import annotations

from dataclasses import dataclass

from cache_schema import latents as lat
from vidihand.training.settings import LoopSettings

# The objective's switches (vidihand/finetune/objective.py implements them). They live here, the
# bottom of the package, so that settings imports no other finetune module: objective and data
# import settings, never the other way round.
TIMESTEP_SCHEMES = ("shifted_grid", "logit_normal", "uniform")
LOSS_WEIGHTINGS = ("wan", "none")


@dataclass(kw_only=True)
class PhaseSettings(LoopSettings):
    """One curriculum phase (the paper's Stage 1a or 1b)."""

    label = "fine-tune phase settings"

    steps: int = 25000
    batch_size: int = 1  # the global batch (paper: 1a 32 on 32 GPUs, 1b 8 on 8 GPUs, tex:1094-1098)
    lr: float = 1e-4
    warmup_steps: int = 500
    checkpoint_every: int = 500
    log_every: int = 10
    kind: str = "skeleton"  # overlay target: skeleton | mesh
    datasets: list | None = None  # None: every dataset in the latent cache
    timestep_scheme: str = "shifted_grid"
    shift: float = 5.0
    loss_weighting: str = "wan"
    init_from: str | None = None  # the phase whose final VACE branch this one starts from

    def check(self) -> None:
        if self.kind not in lat.KINDS:
            raise ValueError(f"phase kind must be one of {lat.KINDS}, got {self.kind!r}")
        if self.timestep_scheme not in TIMESTEP_SCHEMES:
            raise ValueError(f"timestep_scheme must be one of {TIMESTEP_SCHEMES}, got {self.timestep_scheme!r}")
        if self.loss_weighting not in LOSS_WEIGHTINGS:
            raise ValueError(f"loss_weighting must be one of {LOSS_WEIGHTINGS}, got {self.loss_weighting!r}")
