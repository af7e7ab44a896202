"""The fine-tune's data: (x0, context) batches read from the latent cache the `encode` stage wrote."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from cache_schema import latents as lat
from vidihand.data.sampler import GridBatchSampler
from vidihand.finetune.settings import PhaseSettings
from vidihand.training.batching import MicroBatchSampler, datasets_drawn


class LatentBatches:
    """Batches of (x0, context) from the latent cache for one phase: one grid and one dataset per
    batch, dataset weights, rank sharding and exact resume (vidihand.data.sampler)."""

    def __init__(self, root: str | Path, settings: PhaseSettings, rank: int = 0, world_size: int = 1):
        # Global batches cut as one process would, each split into world x grad_accum equal parts
        # (vidihand/training/batching.py): the data of a step does not depend on the resources.
        self.plan = settings.plan(world_size, key=f"fine-tune batch_size ({settings.kind} phase)")
        self.cache = lat.LatentCache(root)
        self.kind = settings.kind
        rows = [
            r
            for r in self.cache.index().to_pylist()
            if r["split"] == settings.split
            and settings.kind in r["kinds"]
            and (not settings.datasets or r["dataset"] in settings.datasets)
        ]
        if not rows:
            raise ValueError(
                f"{root}: no {settings.kind} latents for split {settings.split!r}"
                + (f" in datasets {settings.datasets}" if settings.datasets else "")
                + "; run stage=encode, or check the phase's split/datasets/kind"
            )
        self.rows = rows
        self.sampler = MicroBatchSampler(
            GridBatchSampler(
                [r["dataset"] for r in rows],
                [r["grid"] for r in rows],
                settings.batch_size,
                seed=settings.seed,
                rank=0,
                world_size=1,
                dataset_weights=settings.dataset_weights,
                drop_last=True,
            ),
            self.plan,
            rank,
        )
        self._inactive: dict[str, np.ndarray] = {}

    def read(self, positions: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """x0 [B, 16, F, H, W] and context [B, 96, F, H, W], float32 on the CPU."""
        x0, context = [], []
        for i in positions:
            row = self.rows[i]
            grid = row["grid"]
            if grid not in self._inactive:
                self._inactive[grid] = self.cache.read(grid, lat.INACTIVE, 0)
            x0.append(self.cache.read(grid, self.kind, row["row"]).astype(np.float32))
            context.append(lat.vace_context(self._inactive[grid], self.cache.read(grid, lat.CONTROL, row["row"])))
        return torch.from_numpy(np.stack(x0)), torch.from_numpy(np.stack(context))

    def drawn(self, steps: int) -> dict[str, int]:
        """{dataset: segments} the first `steps` optimizer steps draw, over every rank (recorded in the
        phase's result: which datasets fed it, in which proportion)."""
        return datasets_drawn(self.sampler, [r["dataset"] for r in self.rows], steps)

    def stream(self, epoch: int, done: int):
        """(epoch, steps_done_after, [(first, positions) per micro-batch]) per optimizer step, from a
        saved position (in steps of the epoch) on, forever. `first` is the micro-batch's offset in
        its global batch: per-sample randomness is keyed by it, not by the rank."""
        size = self.plan.micro_batch
        while True:
            steps = self.sampler.step_batches(epoch)
            for index in range(done, len(steps)):
                first = self.sampler.rank * self.plan.grad_accum * size
                yield epoch, index + 1, [(first + a * size, micro) for a, micro in enumerate(steps[index])]
            epoch, done = epoch + 1, 0
