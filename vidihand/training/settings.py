"""The settings every training loop shares: schedule, cadence, seed and the data it reads.

`CADENCE_ONLY` settings decide when a checkpoint is written, never what is trained (a checkpoint
holds all a resumed loop needs, so an uninterrupted run trains the same weights whatever they
say): they are not part of a trained artifact's provenance.

Each loop subclasses `LoopSettings` with its own defaults and fields (the decoder's
`TrainSettings`, the fine-tune's `PhaseSettings`). `from_dict` is strict: a key that is not a
field is an error naming it, so a typo in a config never trains with a silent default.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, ClassVar, Self

CADENCE_ONLY = ("checkpoint_every_s",)


@dataclass(kw_only=True)
class LoopSettings:
    """Fields without a default here are set by each loop's subclass."""

    label: ClassVar[str] = "training settings"  # how an unknown-key error names these settings

    steps: int
    batch_size: int  # the GLOBAL batch of one optimizer step (vidihand/training/batching.py)
    grad_accum: int | None = None  # micro-batches per rank and step; None: from micro_batch, else 1
    micro_batch: int | None = None  # segments per rank and forward pass; None: from grad_accum
    lr: float
    weight_decay: float = 0.01
    warmup_steps: int
    min_lr_ratio: float = 0.0
    grad_clip: float = 1.0  # 0: no clipping
    checkpoint_every: int
    checkpoint_every_s: float | None = None  # also after a step ending this long after the last checkpoint
    log_every: int
    seed: int = 0
    split: str = "train"
    dataset_weights: dict | None = None  # e.g. {arctic: 0.283, hot3d: 0.717}; None: segment-proportional

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> Self:
        """Settings from a config mapping; unknown keys and invalid values raise ValueError."""
        values = dict(values or {})
        known = sorted(f.name for f in fields(cls))
        unknown = set(values) - set(known)
        if unknown:
            raise ValueError(f"unknown {cls.label} {sorted(unknown)}; known: {known}")
        settings = cls(**values)
        settings.check_cadence()
        settings.check()
        return settings

    def check(self) -> None:
        """Raise ValueError for a value out of its range (subclasses check their own fields)."""

    def check_cadence(self) -> None:
        """`checkpoint_every_s`: null or a positive number of seconds (`from_dict` checks it)."""
        s = self.checkpoint_every_s
        if s is not None and (isinstance(s, bool) or not isinstance(s, (int, float)) or not math.isfinite(s) or s <= 0):
            raise ValueError(f"checkpoint_every_s={s!r}: allowed: null or a positive number of seconds")

    def plan(self, world_size: int = 1, key: str = "batch_size", elastic_sizes: list[int] | None = None):
        """The BatchPlan of these settings on `world_size` ranks (BatchPlanError when it does not divide);
        `elastic_sizes`: every size an elastic phase may run on (vidihand/training/batching.py)."""
        from vidihand.training.batching import batch_plan

        return batch_plan(
            self.batch_size, world_size, self.grad_accum, self.micro_batch, key=key, elastic_sizes=elastic_sizes
        )

    def to_dict(self) -> dict:
        return asdict(self)
