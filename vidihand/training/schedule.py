"""The learning-rate schedule and the log / checkpoint cadence every training loop uses."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .settings import LoopSettings


def cosine_with_warmup(step: int, warmup: int, total: int, min_ratio: float = 0.0) -> float:
    """LR multiplier: linear warmup over `warmup` steps, then cosine decay to `min_ratio`."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def lr_scheduler(optimizer: torch.optim.Optimizer, settings: LoopSettings) -> torch.optim.lr_scheduler.LambdaLR:
    """Warmup then cosine decay over `settings.steps`, stepped once per optimizer step."""

    # A plain function (not a partial): LambdaLR keeps a function out of its state dict.
    def multiplier(step: int) -> float:
        return cosine_with_warmup(step, settings.warmup_steps, settings.steps, settings.min_lr_ratio)

    return torch.optim.lr_scheduler.LambdaLR(optimizer, multiplier)


@dataclass(frozen=True)
class Cadence:
    """Which finished steps a loop logs and checkpoints: every N steps, and always the last one."""

    total: int
    log_every: int
    checkpoint_every: int
    log_first: bool = False  # also log step 1 (a first number before the first `log_every`)

    @classmethod
    def of(cls, settings: LoopSettings, log_first: bool = False) -> Cadence:
        return cls(settings.steps, settings.log_every, settings.checkpoint_every, log_first)

    def log(self, step: int) -> bool:
        return step % self.log_every == 0 or step == self.total or (self.log_first and step == 1)

    def checkpoint(self, step: int, stop_at: int | None = None) -> bool:
        """Whether to checkpoint after `step`; `stop_at`, a step the loop ends after, is checkpointed too."""
        return step % self.checkpoint_every == 0 or step == self.total or step == stop_at
