"""Which segments go together in a batch, in which order, on which rank (docs/architecture.md §2).

A *group* is the set of catalog rows that may share a batch: one dataset and one feature grid
(the decoder needs one grid per batch, and the paper draws each batch from a single dataset).

Two kinds of epoch:

* **Natural** (`dataset_weights=None`): every row of every group exactly once. Each group's rows
  are shuffled and cut into batches; all batches are then shuffled together, so a batch comes
  from dataset d with probability (its batch count / all batches) — proportional to its segment
  count — and, within d, from grid g in proportion to g's rows.
* **Weighted** (`dataset_weights={"arctic": 0.283, "hot3d": 0.717}`): the weight of d is the
  probability that a batch is drawn from d (datasets not named get weight 0 and are never
  drawn). An epoch is a fixed number of batches (`batches_per_epoch`, default: as many as the
  natural epoch of the weighted datasets has); each batch first draws its dataset, then takes
  the next batch of that dataset's own stream. A dataset's stream is a sequence of *passes*,
  each pass one shuffled natural epoch of that dataset alone (grids in proportion to rows), so
  within an epoch a segment repeats only after all of its dataset was seen (sampling with
  replacement across passes, never within one).

Both are pure functions of (catalog, settings, seed, epoch): epoch e with seed s is the same
list of batches in every process, which is what makes sharding and mid-epoch resume exact.
The global list of an epoch is dealt round-robin to ranks (`batches[rank::world_size]`);
within a rank the loader deals batches to its workers in order, so every (rank, worker) pair
reads a disjoint share and the union is the epoch.

`drop_last=True` (the default, for DDP training): partial batches (a group's tail) are dropped
and the epoch is cut to a multiple of `world_size`, so every rank takes the same number of
steps. `drop_last=False`: every row exactly once; ranks may then differ by one batch and the
last batch of a group may be short.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence

import numpy as np

NATURAL_STREAM, WEIGHTED_DRAW, WEIGHTED_PASS = 0, 1, 2  # sub-streams of one (seed, epoch)


def epoch_rng(seed: int, epoch: int, *stream: int) -> np.random.Generator:
    """A generator that depends only on its integer arguments (never on process state)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, epoch, *stream])))


def group_rows(datasets: Sequence[str], grids: Sequence[str]) -> dict[tuple[str, str], np.ndarray]:
    """Catalog positions per (dataset, grid), groups in sorted order, positions ascending."""
    keys = np.array([f"{d}\x00{g}" for d, g in zip(datasets, grids)], dtype=object)
    groups: dict[tuple[str, str], np.ndarray] = {}
    for key in sorted(set(keys.tolist())):
        dataset, grid = key.split("\x00")
        groups[(dataset, grid)] = np.flatnonzero(keys == key)
    return groups


def cut_batches(rows: np.ndarray, batch_size: int, drop_last: bool) -> list[list[int]]:
    """[n] positions -> consecutive batches of `batch_size` (the short tail kept unless drop_last)."""
    stop = len(rows) - len(rows) % batch_size if drop_last else len(rows)
    return [rows[i : i + batch_size].tolist() for i in range(0, stop, batch_size)]


def natural_batches(
    groups: Mapping[tuple[str, str], np.ndarray], batch_size: int, drop_last: bool, rng: np.random.Generator | None
) -> list[list[int]]:
    """One pass over `groups`: rows shuffled within each group, batches shuffled across groups.
    rng None keeps the catalog order (evaluation)."""
    batches: list[list[int]] = []
    for rows in groups.values():
        batches += cut_batches(rng.permutation(rows) if rng is not None else rows, batch_size, drop_last)
    if rng is not None:
        batches = [batches[i] for i in rng.permutation(len(batches))]
    return batches


class GridBatchSampler:
    """Batches of catalog positions: never mixing grids or datasets, seeded, sharded, resumable.

    datasets, grids: per catalog position, its dataset name and feature grid name.
    The sampler holds no position; the loader keeps (epoch, batches_done) and asks for
    `rank_batches(epoch)[batches_done:]`.
    """

    def __init__(
        self,
        datasets: Sequence[str],
        grids: Sequence[str],
        batch_size: int,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        dataset_weights: Mapping[str, float] | None = None,
        drop_last: bool = True,
        shuffle: bool = True,
        batches_per_epoch: int | None = None,
    ):
        if len(datasets) != len(grids):
            raise ValueError(f"datasets ({len(datasets)}) and grids ({len(grids)}) must have one entry per row")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is not in 0…{world_size - 1} (world_size={world_size})")
        if seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed}")
        self.batch_size, self.seed, self.rank, self.world_size = int(batch_size), int(seed), int(rank), int(world_size)
        self.drop_last, self.shuffle = bool(drop_last), bool(shuffle)
        self.groups = group_rows(datasets, grids)
        self.weights = self._normalised_weights(dataset_weights)
        if self.weights is not None and not shuffle:
            raise ValueError("dataset_weights draw batches at random; shuffle=False only applies to natural epochs")
        self.num_batches = self._global_batch_count(batches_per_epoch)
        self.fingerprint = hashlib.sha256(
            repr((sorted((k, v.tolist()) for k, v in self.groups.items()), len(datasets))).encode()
        ).hexdigest()[:16]

    # ------------------------------------------------------------------ set-up

    def _normalised_weights(self, weights: Mapping[str, float] | None) -> dict[str, float] | None:
        if weights is None:
            return None
        present = sorted({d for d, _ in self.groups})
        unknown = sorted(set(weights) - set(present))
        if unknown:
            raise ValueError(
                f"dataset_weights name {unknown}, which have no segments here; datasets present: {present}"
            )
        values = {d: float(w) for d, w in weights.items()}
        if any(not np.isfinite(w) or w < 0 for w in values.values()) or sum(values.values()) <= 0:
            raise ValueError(f"dataset_weights must be finite, >= 0 and not all zero; got {dict(weights)}")
        total = sum(values.values())
        out = {d: w / total for d, w in sorted(values.items()) if w > 0}
        for d in out:
            if not natural_batches(self._groups_of(d), self.batch_size, self.drop_last, None):
                raise ValueError(
                    f"dataset {d!r} has fewer segments per grid than batch_size={self.batch_size} "
                    "and drop_last=True, so it yields no batch; lower batch_size or set drop_last=False"
                )
        return out

    def _groups_of(self, dataset: str) -> dict[tuple[str, str], np.ndarray]:
        return {k: v for k, v in self.groups.items() if k[0] == dataset}

    def _global_batch_count(self, batches_per_epoch: int | None) -> int:
        if self.weights is None:
            if batches_per_epoch is not None:
                raise ValueError("batches_per_epoch applies to weighted epochs only (pass dataset_weights)")
            n = len(natural_batches(self.groups, self.batch_size, self.drop_last, None))
        elif batches_per_epoch is not None:
            n = int(batches_per_epoch)
        else:
            kept = {k: v for k, v in self.groups.items() if k[0] in self.weights}
            n = len(natural_batches(kept, self.batch_size, self.drop_last, None))
        if self.drop_last or self.weights is not None:
            n -= n % self.world_size  # equal steps on every rank
        if n < 1:
            raise ValueError(
                f"an epoch has no batch: {sum(len(v) for v in self.groups.values())} segments, "
                f"batch_size={self.batch_size}, world_size={self.world_size}, drop_last={self.drop_last}"
            )
        return n

    # ------------------------------------------------------------------ epochs

    def epoch_batches(self, epoch: int) -> list[list[int]]:
        """Every rank's batches of one epoch, in global order (a pure function of seed and epoch)."""
        if self.weights is None:
            rng = epoch_rng(self.seed, epoch, NATURAL_STREAM) if self.shuffle else None
            batches = natural_batches(self.groups, self.batch_size, self.drop_last, rng)
            return batches[: self.num_batches]
        return self._weighted_batches(epoch)

    def _weighted_batches(self, epoch: int) -> list[list[int]]:
        names = list(self.weights)
        draws = epoch_rng(self.seed, epoch, WEIGHTED_DRAW).choice(
            len(names), size=self.num_batches, p=[self.weights[d] for d in names]
        )
        batches: list[list[int] | None] = [None] * self.num_batches
        for d_index, dataset in enumerate(names):
            slots = np.flatnonzero(draws == d_index)
            stream: list[list[int]] = []
            pass_index = 0
            while len(stream) < len(slots):  # as many passes over this dataset as its draws need
                rng = epoch_rng(self.seed, epoch, WEIGHTED_PASS, d_index, pass_index)
                stream += natural_batches(self._groups_of(dataset), self.batch_size, self.drop_last, rng)
                pass_index += 1
            for slot, batch in zip(slots, stream):
                batches[slot] = batch
        return batches  # type: ignore[return-value]

    def rank_batches(self, epoch: int) -> list[list[int]]:
        """This rank's share of an epoch: every world_size-th batch, starting at `rank`."""
        return self.epoch_batches(epoch)[self.rank :: self.world_size]

    def __len__(self) -> int:
        """Batches per epoch on this rank."""
        return len(range(self.rank, self.num_batches, self.world_size))

    def settings(self) -> dict:
        """What must match for a saved position to mean the same batches on resume."""
        return {
            "seed": self.seed,
            "batch_size": self.batch_size,
            "world_size": self.world_size,
            "drop_last": self.drop_last,
            "shuffle": self.shuffle,
            "dataset_weights": self.weights,
            "batches_per_epoch": self.num_batches,
            "catalog": self.fingerprint,
        }
