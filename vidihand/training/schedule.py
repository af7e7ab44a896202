"""The learning-rate schedule and the log / checkpoint cadence every training loop uses."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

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
    """Which finished steps a loop logs and checkpoints: every N steps, and always the last one;
    with `checkpoint_every_s`, also the first step that ends that many seconds after the last
    checkpoint (or the loop's start)."""

    total: int
    log_every: int
    checkpoint_every: int
    log_first: bool = False  # also log step 1 (a first number before the first `log_every`)
    checkpoint_every_s: float | None = None
    _last: list[float] = field(default_factory=lambda: [time.monotonic()], compare=False, repr=False)

    @classmethod
    def of(cls, settings: LoopSettings, log_first: bool = False) -> Cadence:
        every_s = settings.checkpoint_every_s
        return cls(settings.steps, settings.log_every, settings.checkpoint_every, log_first, every_s)

    def log(self, step: int) -> bool:
        return step % self.log_every == 0 or step == self.total or (self.log_first and step == 1)

    def checkpoint(self, step: int, stop_at: int | None = None) -> bool:
        """Whether to checkpoint after `step`; `stop_at`, a step the loop ends after, is checkpointed too.

        Every rank calls it after every step. The wall clock differs between ranks, so with
        `checkpoint_every_s` the ranks agree (one all-reduce of a flag per step): a checkpoint is
        a collective (the barrier after it, FSDP's gathering)."""
        due = step % self.checkpoint_every == 0 or step == self.total or step == stop_at
        if self.checkpoint_every_s is None:
            return due
        due = _any_rank(due or time.monotonic() - self._last[0] >= self.checkpoint_every_s)
        if due:
            self._last[0] = time.monotonic()
        return due


def _any_rank(flag: bool) -> bool:
    """True on every rank when it is true on any (one process: `flag`)."""
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return flag
    on = torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else torch.device("cpu")
    value = torch.tensor([int(flag)], device=on)
    dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return bool(value.item())
