"""What a caller hands a training loop: progress and fault injection arrive as callbacks, never
through the environment (the library reads no variable to decide to log, wait or crash).

Every loop takes, as keyword arguments:

    wrap_model(model) -> model       DDP / FSDP wrapping, done by the caller (Ray Train)
    barrier()                        all ranks meet after a checkpoint is written
    log(step, scalars)               rank 0, at the log cadence: {"loss": ..., "lr": ...}
    after_checkpoint(step)           every rank, after the barrier that follows the checkpoint of
                                     `step` (tests use it to die as kill -9 would: pipeline/faults.py)
"""

from __future__ import annotations

from collections.abc import Callable

import torch

WrapModel = Callable[[torch.nn.Module], torch.nn.Module]
Barrier = Callable[[], None]
StepLog = Callable[[int, dict], None]
AfterCheckpoint = Callable[[int], None]


def keep_model(model: torch.nn.Module) -> torch.nn.Module:
    """No wrapping (one process)."""
    return model


def no_barrier() -> None:
    """Nothing to wait for (one process)."""


def no_log(step: int, scalars: dict) -> None:
    """Drop the scalars."""


def no_after_checkpoint(step: int) -> None:
    """Carry on."""
