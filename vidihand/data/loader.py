"""Streaming loader over the feature cache for decoder training (docs/architecture.md §2).

    build_loader(...) -> FeatureLoader
      for batch in loader:          # one epoch (or what is left of it after a resume)
          batch.features            [B, C, F_lat, H_pat, W_pat] cache dtype (float16): the trainer casts
          batch.intrinsics          [B, 4] float32 fx, fy, cx, cy of the padded frames
          batch.image_size          [B, 2] float32 unpadded (width, height) px
          batch.num_frames          T (int), batch.padded_wh (W_pad, H_pad), batch.grid
          batch.targets             vidihand.decoder.losses.Targets [B, T, 2, ...]
          batch.segment_ids         list of B ids

A batch is one (dataset, grid) group (vidihand.data.sampler). Each batch reads one shard per
segment (cache_schema.shards) into one buffer of shape [B, F, C, H, W] — the order the shards
store — and `features` is its permuted [B, C, F, H, W] view: reordering would cost a full
extra copy, and the decoder's tokenizer reorders to [B, F, H, W, C] anyway (pass
`contiguous=True` for a contiguous tensor). In the trainer's process batch buffers are recycled
once the trainer has dropped a batch (vidihand.data.buffers: fresh memory costs a page-zeroing
pass); in a DataLoader worker they are shared memory, so the batch arrives without a copy.

Position: `state_dict()` = {epoch, batches_done, + settings}; `batches_done` counts batches
already handed out, so a checkpoint taken after training on a batch resumes with the next one.
Iterating after `load_state_dict` yields exactly the remaining batches of that epoch.
"""

from __future__ import annotations

import logging
import os
import threading
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields, replace
from pathlib import Path

import torch
from torch.utils.data import DataLoader, Dataset

from cache_schema.features import FeatureCache
from cache_schema.shards import ShardReader
from vidihand.data.buffers import BufferPool
from vidihand.data.catalog import Catalog, build_catalog
from vidihand.data.sampler import GridBatchSampler
from vidihand.data.targets import GroundTruth
from vidihand.decoder.losses import Targets

log = logging.getLogger(__name__)
_LAZY = threading.Lock()  # guards lazy per-process state of readers shared by thread workers


def _fresh_lock_in_child() -> None:
    global _LAZY
    _LAZY = threading.Lock()  # a lock held by another thread at fork time would never be released


os.register_at_fork(after_in_child=_fresh_lock_in_child)
WORKER_TYPES = ("process", "thread")


@dataclass
class Batch:
    features: torch.Tensor  # [B, C, F_lat, H_pat, W_pat] cache dtype
    intrinsics: torch.Tensor  # [B, 4] float32
    image_size: torch.Tensor  # [B, 2] float32 (W, H) unpadded
    num_frames: int  # T
    targets: Targets
    segment_ids: list[str]
    grid: str  # feature grid name
    padded_wh: tuple[int, int]  # (W_pad, H_pad)

    def __len__(self) -> int:
        return len(self.segment_ids)

    def _map(self, fn) -> Batch:
        targets = replace(self.targets, **{f.name: fn(getattr(self.targets, f.name)) for f in fields(self.targets)})
        return replace(
            self,
            features=fn(self.features),
            intrinsics=fn(self.intrinsics),
            image_size=fn(self.image_size),
            targets=targets,
        )

    def to(self, device, non_blocking: bool = False) -> Batch:
        """Every tensor to `device` (dtypes kept: features stay in the cache dtype)."""
        return self._map(lambda t: t.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> Batch:
        """Page-locked copies, for asynchronous host-to-GPU copies (DataLoader's pin_memory calls this)."""
        return self._map(lambda t: t.pin_memory())


class FeatureBatchReader(Dataset):
    """Map-style dataset whose items are whole batches: `reader[[i, j, ...]] -> Batch` (catalog positions)."""

    def __init__(
        self,
        catalog: Catalog,
        features_root: str | Path,
        tap: str,
        ground_truth: GroundTruth,
        io_threads: int = 1,
        contiguous: bool = False,
        node_cache: Mapping | None = None,
    ):
        """`node_cache`: {cache_dir, limit_bytes, depth} to read whole shard files through a
        node-local cache (cache_schema/node_cache.py; `data.cache_dir`, `data.cache_limit_gb`)."""
        self.catalog, self.tap, self.ground_truth = catalog, tap, ground_truth
        self.node_cache_settings = dict(node_cache) if node_cache else None
        self._node_cache = None
        self.cache = FeatureCache(features_root)
        self.io_threads, self.contiguous = max(1, int(io_threads)), bool(contiguous)
        self._readers: dict[str, ShardReader] = {}
        self._pool: ThreadPoolExecutor | None = None
        self._pool_pid = 0  # a forked worker inherits the object but not its threads
        self.buffers = BufferPool()  # batch buffers: recycled here, shared memory in a worker
        self.bfloat16 = self.cache.attrs().get("dtype") == "bfloat16"

    def __getstate__(self):  # threads do not cross process boundaries; workers make their own
        return {**self.__dict__, "_pool": None, "_node_cache": None, "_readers": {}}

    def node_cache(self):
        """This process's node cache (one per process; processes of a node share its folder)."""
        if self.node_cache_settings is None:
            return None
        if self._node_cache is None:
            from cache_schema.node_cache import NodeCache

            self._node_cache = NodeCache.open(self.cache.root, self.node_cache_settings)
        return self._node_cache

    def __len__(self) -> int:
        return len(self.catalog)

    def shard_reader(self, grid: str) -> ShardReader:
        with _LAZY:
            if grid not in self._readers:
                self._readers[grid] = ShardReader(self.cache, grid, self.tap, self.node_cache())
            return self._readers[grid]

    def segment_pool(self) -> ThreadPoolExecutor:
        with _LAZY:
            if self._pool is None or self._pool_pid != os.getpid():
                self._pool = ThreadPoolExecutor(self.io_threads, thread_name_prefix="vidihand-shards")
                self._pool_pid = os.getpid()
            return self._pool

    def read_features(self, positions: Sequence[int]) -> torch.Tensor:
        """[B, C, F, H, W] view of a [B, F, C, H, W] buffer filled one shard per segment."""
        cat = self.catalog
        grids = {cat.grids[p] for p in positions}
        if len(grids) != 1:
            raise ValueError(f"a batch must hold one feature grid, got {sorted(grids)}")
        reader = self.shard_reader(grids.pop())
        c, f, h, w = reader.shape
        buffer = self.buffers.take((len(positions), f, c, h, w), getattr(torch, reader.dtype.name))
        array = buffer.numpy()

        def read(i: int) -> None:
            reader.read_into(int(cat.rows[positions[i]]), array[i])

        reader.prefetch(int(cat.rows[p]) for p in positions)  # the batch's shards, fetched in parallel

        if self.io_threads > 1 and len(positions) > 1:
            list(self.segment_pool().map(read, range(len(positions))))
        else:
            for i in range(len(positions)):
                read(i)
        features = buffer.permute(0, 2, 1, 3, 4)
        if self.bfloat16:  # a bfloat16 cache holds the raw bits as uint16 (cache_schema/features.py)
            features = features.view(torch.bfloat16)
        return features.contiguous() if self.contiguous else features

    def __getitem__(self, positions: Sequence[int]) -> Batch:
        cat = self.catalog
        positions = [int(p) for p in positions]
        t = {int(cat.num_frames[p]) for p in positions}
        wh = {tuple(int(v) for v in cat.padded_wh[p]) for p in positions}
        if len(t) != 1 or len(wh) != 1:  # same feature grid but different frames: a broken store
            raise ValueError(
                f"segments {[cat.segment_ids[p] for p in positions]} share a feature grid but not "
                f"the frame count / padded size ({sorted(t)}, {sorted(wh)})"
            )
        ids = [cat.segment_ids[p] for p in positions]
        intrinsics = torch.from_numpy(cat.intrinsics[positions])
        image_size = torch.from_numpy(cat.image_size[positions])
        num_frames, padded_wh = t.pop(), wh.pop()
        return Batch(
            features=self.read_features(positions),
            intrinsics=intrinsics,
            image_size=image_size,
            num_frames=num_frames,
            targets=self.ground_truth.targets(ids, num_frames, intrinsics, image_size, padded_wh),
            segment_ids=ids,
            grid=cat.grids[positions[0]],
            padded_wh=padded_wh,
        )


def _unchanged(batch: Batch) -> Batch:
    return batch


def _single_thread_worker(_: int) -> None:
    torch.set_num_threads(1)  # workers only read and index; torch threads would oversubscribe cores


class FeatureLoader:
    """Iterable of `Batch` over one rank's share of each epoch; resumable mid-epoch."""

    def __init__(
        self,
        reader: FeatureBatchReader,
        sampler: GridBatchSampler,
        num_workers: int = 0,
        prefetch_factor: int = 2,
        pin_memory: bool = False,
        device=None,
        worker_type: str = "thread",
        multiprocessing_context=None,
    ):
        if worker_type not in WORKER_TYPES:
            raise ValueError(f"worker_type must be one of {WORKER_TYPES}, got {worker_type!r}")
        if pin_memory and not torch.cuda.is_available():
            log.warning("pin_memory=True without a CUDA device: ignored")
            pin_memory = False
        self.reader, self.sampler = reader, sampler
        self.num_workers, self.prefetch_factor = int(num_workers), max(1, int(prefetch_factor))
        self.pin_memory, self.worker_type, self.mp_context = pin_memory, worker_type, multiprocessing_context
        self.device = torch.device(device) if device is not None else None
        self.epoch, self.batches_done = 0, 0
        # Batches alive at once in this process: those in flight, the trainer's, one being made.
        in_flight = self.num_workers * self.prefetch_factor if worker_type == "thread" else 0
        reader.buffers.capacity = in_flight + 3

    def __len__(self) -> int:
        """Batches per epoch on this rank."""
        return len(self.sampler)

    # ------------------------------------------------------------------ position

    def state_dict(self) -> dict:
        return {
            "epoch": self.epoch,
            "batches_done": self.batches_done,
            **self.sampler.settings(),
            "segments": self.reader.catalog.fingerprint(),
        }

    def load_state_dict(self, state: Mapping) -> None:
        mine = self.state_dict()
        differ = {
            k: (state.get(k), v) for k, v in mine.items() if k not in ("epoch", "batches_done") and state.get(k) != v
        }
        if differ:
            raise ValueError(
                "loader state was saved with other settings, so its position would name other "
                f"batches: {', '.join(f'{k}: saved {a!r}, now {b!r}' for k, (a, b) in differ.items())}"
            )
        self.epoch, self.batches_done = int(state["epoch"]), int(state["batches_done"])

    def set_epoch(self, epoch: int) -> None:
        self.epoch, self.batches_done = int(epoch), 0

    # ------------------------------------------------------------------ iteration

    def __iter__(self) -> Iterator[Batch]:
        if self.batches_done >= len(self):  # saved right after an epoch's last batch
            self.epoch, self.batches_done = self.epoch + 1, 0
        remaining = self.sampler.rank_batches(self.epoch)[self.batches_done :]
        for batch in self._produce(remaining):
            if self.pin_memory and not (self.num_workers > 0 and self.worker_type == "process"):
                batch = batch.pin_memory()
            if self.device is not None:
                batch = batch.to(self.device, non_blocking=self.pin_memory)
            self.batches_done += 1  # counted before the trainer sees it (see module docstring)
            yield batch
        self.epoch, self.batches_done = self.epoch + 1, 0

    def _produce(self, batches: list[list[int]]) -> Iterator[Batch]:
        if self.num_workers == 0 or not batches:
            for positions in batches:
                yield self.reader[positions]
        elif self.worker_type == "thread":
            yield from self._threaded(batches)
        else:
            yield from DataLoader(
                self.reader,
                sampler=batches,
                batch_size=None,
                collate_fn=_unchanged,
                num_workers=self.num_workers,
                prefetch_factor=self.prefetch_factor,
                pin_memory=self.pin_memory,
                worker_init_fn=_single_thread_worker,
                multiprocessing_context=self.mp_context,
            )

    def _threaded(self, batches: list[list[int]]) -> Iterator[Batch]:
        """Batches read by a thread pool, up to num_workers * prefetch_factor in flight, yielded in order."""
        with ThreadPoolExecutor(self.num_workers, thread_name_prefix="vidihand-batches") as pool:
            pending: deque = deque()
            todo = iter(batches)
            for positions in todo:
                pending.append(pool.submit(self.reader.__getitem__, positions))
                if len(pending) >= self.num_workers * self.prefetch_factor:
                    break
            while pending:
                batch = pending.popleft().result()
                nxt = next(todo, None)
                if nxt is not None:
                    pending.append(pool.submit(self.reader.__getitem__, nxt))
                yield batch


def build_loader(
    features_root: str | Path,
    segments_root: str | Path,
    tap: str,
    split: str | Sequence[str] | None = "train",
    batch_size: int = 16,
    seed: int = 0,
    rank: int = 0,
    world_size: int = 1,
    num_workers: int = 0,
    dataset_weights: Mapping[str, float] | str | None = None,
    drop_last: bool = True,
    device=None,
    *,
    shuffle: bool = True,
    datasets: Sequence[str] | None = None,
    batches_per_epoch: int | None = None,
    prefetch_factor: int = 2,
    pin_memory: bool = False,
    worker_type: str = "thread",
    io_threads: int = 1,
    contiguous: bool = False,
    skip_incomplete: bool = False,
    multiprocessing_context=None,
    node_cache: Mapping | None = None,
) -> FeatureLoader:
    """The decoder-training loader of one tap over one split (see vidihand.data.sampler for epochs).

    dataset_weights: None or "natural" = every segment once per epoch; a mapping = probability
    per dataset that a batch comes from it (unnamed datasets are not drawn). `datasets` restricts
    the catalog. The ground-truth table is read here, once, before any worker starts.

    num_workers batches are read in parallel, `prefetch_factor` each ahead. worker_type "thread"
    (default) reads in this process — shard reads release the GIL and land in recycled buffers;
    "process" uses torch DataLoader workers with shared-memory batches. Threads measured faster
    (benchmarks/cache_read.py: ~1.5x raw cold with 4 threads vs ~0.65x for 4 processes, which pay
    fresh shared memory plus a remap per batch). io_threads > 1 also reads a batch's segments in
    parallel. pin_memory/device: batches are pinned and moved with non_blocking copies.
    node_cache: {cache_dir, limit_bytes, depth}: shard files read through a node-local cache
    (cache_schema/node_cache.py), the same bytes.
    """
    if isinstance(dataset_weights, str):
        if dataset_weights != "natural":
            raise ValueError(f"dataset_weights must be a mapping, None or 'natural', got {dataset_weights!r}")
        dataset_weights = None
    catalog = build_catalog(
        features_root, segments_root, tap, split=split, datasets=datasets, skip_incomplete=skip_incomplete
    )
    sampler = GridBatchSampler(
        catalog.datasets,
        catalog.grids,
        batch_size,
        seed=seed,
        rank=rank,
        world_size=world_size,
        dataset_weights=dataset_weights,
        drop_last=drop_last,
        shuffle=shuffle,
        batches_per_epoch=batches_per_epoch,
    )
    truth = GroundTruth.load(segments_root, catalog.segment_ids)
    reader = FeatureBatchReader(
        catalog, features_root, tap, truth, io_threads=io_threads, contiguous=contiguous, node_cache=node_cache
    )
    return FeatureLoader(
        reader,
        sampler,
        num_workers=num_workers,
        prefetch_factor=prefetch_factor,
        pin_memory=pin_memory,
        device=device,
        worker_type=worker_type,
        multiprocessing_context=multiprocessing_context,
    )
