"""Global batch, data-parallel ranks and gradient accumulation (paper tex:1094-1102).

A loop's `batch_size` is the paper's *global* batch: the segments one optimizer step averages
over, whatever the hardware (decoder 16; Stage 1a 32 on 32 GPUs x 1; Stage 1b 8 on 8 GPUs x 1).
On `world_size` ranks with `grad_accum` micro-batches per step each rank reads

    micro_batch = batch_size / (world_size x grad_accum)

segments per forward pass, and the step's gradient is the mean over all world x accum micro-batches
(each micro loss is scaled by 1 / grad_accum; DDP averages across ranks). The LR schedule and the
step counter count optimizer steps, never micro-batches.

Which segments form a global batch does not depend on the resources: the sampler
(vidihand.data.sampler) cuts the epoch into global batches as one process would, and
`MicroBatchSampler` splits each global batch into world x accum equal contiguous parts, part
`rank * grad_accum + a` going to rank `rank` as its a-th micro-batch. So 1 rank x accumulation 4,
2 x 2 and 4 x 1 see the same parts and train the same parameters up to float summation order.
A short last batch of a group (`drop_last=False`) of n < batch_size segments uses its first
floor(n / parts) * parts segments (none when n < parts) so every part of a step has the same
size: only there can the resources change which segments are trained on. An elastic phase, whose
world size may change between attempts, cuts every tail to a multiple of `tail_parts`, the least
common multiple of the parts of every size it may run on (`batch_plan(..., elastic_sizes=)`), so
that its steps, and where a resumed attempt continues in the epoch, are the same on each of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


class BatchPlanError(ValueError):
    """A global batch that the ranks and accumulation steps do not divide."""


@dataclass(frozen=True)
class BatchPlan:
    """How one optimizer step's global batch is spread over ranks and accumulation steps."""

    global_batch: int
    world_size: int = 1
    grad_accum: int = 1
    tail_multiple: int = 0  # an elastic phase's: the lcm of its sizes' parts (0: this plan's parts)

    @property
    def parts(self) -> int:
        """Micro-batches per optimizer step over all ranks."""
        return self.world_size * self.grad_accum

    @property
    def tail_parts(self) -> int:
        """A short global batch is cut to a multiple of this (a multiple of `parts`)."""
        return self.tail_multiple or self.parts

    @property
    def micro_batch(self) -> int:
        """Segments per forward pass on one rank."""
        return self.global_batch // self.parts


def batch_plan(
    global_batch: int,
    world_size: int = 1,
    grad_accum: int | None = None,
    micro_batch: int | None = None,
    key: str = "batch_size",
    elastic_sizes: list[int] | None = None,
) -> BatchPlan:
    """The plan for a global batch on `world_size` ranks; accumulation given or derived from `micro_batch`.

    Args:
        global_batch: The global batch (the config's `batch_size`).
        world_size: Data-parallel ranks.
        grad_accum: Micro-batches per rank and step; None derives it from `micro_batch` (or 1).
        micro_batch: Segments per rank and forward pass; None derives it from `grad_accum`.
        key: How the error names the global batch setting (e.g. `decoder.train.batch_size`).
        elastic_sizes: Every world size an elastic phase may run on (`usable_world_sizes`): short
            batches are then cut alike on each (see the module docstring).

    Raises:
        BatchPlanError: A value below 1, both given and inconsistent, or a global batch that
            world_size x grad_accum (or world_size x micro_batch) does not divide; the message names
            every number and what would divide.
    """
    for name, value in (("batch_size", global_batch), ("world_size", world_size)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise BatchPlanError(f"{key}: {name}={value!r} must be an integer >= 1")
    for name, value in (("grad_accum", grad_accum), ("micro_batch", micro_batch)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise BatchPlanError(f"{key}: {name}={value!r} must be an integer >= 1 or null")
    given_accum = grad_accum
    if micro_batch is not None:
        if global_batch % (world_size * micro_batch):
            raise BatchPlanError(
                f"{key}={global_batch} (the global batch) is not a multiple of {world_size} rank(s) x "
                f"micro_batch {micro_batch} = {world_size * micro_batch}; choose a micro_batch that divides "
                f"{global_batch // world_size if global_batch % world_size == 0 else global_batch} or change the "
                "batch or the number of workers"
            )
        derived = global_batch // (world_size * micro_batch)
        if grad_accum is not None and grad_accum != derived:
            raise BatchPlanError(
                f"{key}={global_batch} on {world_size} rank(s): grad_accum={grad_accum} and micro_batch={micro_batch} "
                f"disagree ({world_size} x {grad_accum} x {micro_batch} = {world_size * grad_accum * micro_batch}); "
                "give one of them"
            )
        grad_accum = derived
    grad_accum = 1 if grad_accum is None else grad_accum
    parts = world_size * grad_accum
    if global_batch % parts:
        divisors = [d for d in range(1, global_batch + 1) if global_batch % d == 0 and d % world_size == 0]
        hint = (
            f"grad_accum in {[d // world_size for d in divisors]}"
            if divisors
            else f"a number of workers that divides {global_batch}"
        )
        raise BatchPlanError(
            f"{key}={global_batch} (the global batch) does not divide into {world_size} rank(s) x grad_accum "
            f"{grad_accum} = {parts} equal micro-batches; use {hint}, or another batch size"
        )
    tail = 0
    if elastic_sizes and len(elastic_sizes) > 1:
        tail = math.lcm(*(batch_plan(global_batch, w, given_accum, micro_batch).parts for w in elastic_sizes))
    return BatchPlan(global_batch, world_size, grad_accum, tail)


def usable_world_sizes(
    global_batch: int, low: int, high: int, grad_accum: int | None = None, micro_batch: int | None = None
) -> list[int]:
    """The world sizes in [low, high] on which `batch_plan` divides the global batch.

    An elastic phase (Ray Train's `(min_workers, max_workers)`) may find room for any size in its
    range; on a resize each rank recomputes its plan from the same global batch, accumulation and
    micro-batch settings, so only these sizes keep every optimizer step's segments unchanged.
    """
    sizes = []
    for world in range(max(1, low), high + 1):
        try:
            batch_plan(global_batch, world, grad_accum, micro_batch)
        except BatchPlanError:
            continue
        sizes.append(world)
    return sizes


def largest_usable(sizes: list[int], room: int) -> int:
    """The largest of `sizes` not above `room` workers (0 when even the smallest does not fit):
    an elastic phase placed on room for a size that does not divide its global batch runs on fewer."""
    return max((s for s in sizes if s <= room), default=0)


class MicroBatchSampler:
    """This rank's micro-batches of a global-batch sampler (see the module docstring).

    `inner` is a `GridBatchSampler` built for ONE process (rank 0 of world 1) with the global batch
    size, so its epochs do not depend on the resources. `rank_batches(epoch)` is this rank's list of
    micro-batches, `grad_accum` consecutive ones per optimizer step; `settings()` is the inner
    sampler's (resource-free: a position saved in steps means the same batches on other resources).
    """

    def __init__(self, inner, plan: BatchPlan, rank: int = 0):
        if not 0 <= rank < plan.world_size:
            raise ValueError(f"rank {rank} is not in 0…{plan.world_size - 1} (world_size={plan.world_size})")
        if inner.world_size != 1 or inner.batch_size != plan.global_batch:
            raise ValueError("MicroBatchSampler needs a one-process sampler cut into global batches")
        self.inner, self.plan, self.rank = inner, plan, int(rank)

    def global_batches(self, epoch: int) -> list[list[int]]:
        """The epoch's global batches that yield a step (a short tail is cut to a multiple of the parts)."""
        out = []
        for batch in self.inner.epoch_batches(epoch):
            keep = len(batch) - len(batch) % self.plan.tail_parts
            if keep:
                out.append(batch[:keep])
        return out

    def split(self, batch: list[int]) -> list[list[int]]:
        """This rank's `grad_accum` micro-batches of one global batch, in order."""
        size = len(batch) // self.plan.parts
        first = self.rank * self.plan.grad_accum
        return [batch[(first + a) * size : (first + a + 1) * size] for a in range(self.plan.grad_accum)]

    def step_batches(self, epoch: int) -> list[list[list[int]]]:
        """Per optimizer step of the epoch: this rank's micro-batches."""
        return [self.split(b) for b in self.global_batches(epoch)]

    def rank_batches(self, epoch: int) -> list[list[int]]:
        return [micro for step in self.step_batches(epoch) for micro in step]

    def __len__(self) -> int:
        """Micro-batches per epoch on this rank (epoch 0's: only a weighted epoch's cut tails can vary)."""
        return len(self.global_batches(0)) * self.plan.grad_accum

    def settings(self) -> dict:
        return self.inner.settings()


def datasets_drawn(sampler: MicroBatchSampler, datasets, steps: int) -> dict[str, int]:
    """{dataset: segments} that the first `steps` optimizer steps of `sampler` draw over every rank
    (its global batches replayed: seeded, no data read), `datasets[position]` naming each catalog
    row's dataset. A training run records it so that one can see which datasets fed it, and in
    which proportion; a resumed run replays the same steps and so records the same counts."""
    counts: dict[str, int] = {}
    epoch, left = 0, int(steps)
    while left > 0:
        batches = sampler.global_batches(epoch)
        if not batches:
            break
        for batch in batches[:left]:
            for position in batch:
                counts[datasets[position]] = counts.get(datasets[position], 0) + 1
        left -= min(left, len(batches))
        epoch += 1
    return dict(sorted(counts.items()))
