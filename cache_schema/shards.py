"""Read one segment's feature shard straight into a batch buffer (one copy: page cache -> tensor).

`FeatureCache.read` goes through zarr's codec pipeline, which copies each inner chunk twice
and runs on zarr's single event-loop thread; measured on a 23 MB shard it delivers a fraction
of what a plain `read()` of the same file does (benchmarks/cache_read.py). For the layout the
feature cache writes without a codec (cache_schema/sharding.py: k segments per shard file,
inner chunks of one latent frame `[1, C, 1, H, W]`, raw little-endian bytes, the index at the
end) one segment's inner chunks are, back to back, exactly its array in `[F, C, H, W]` order.
So we read them with one `preadv` into a `[F, C, H, W]` buffer and hand the caller the permuted
`[C, F, H, W]` view; the shard's index is read once per shard file and kept while the file is
unchanged (size and mtime), so a segment costs one read request. Any other layout (a codec)
falls back to `FeatureCache.read`, so the result is always the array zarr would return;
tests/test_loader.py checks the two agree bit for bit.
"""

from __future__ import annotations

import os
from collections import OrderedDict

import numpy as np
import zarr

from . import integrity, sharding
from .features import FEATURES, REPAIR, FeatureCache
from .node_cache import NodeCache
from .storage import FileReader, relative_key, zarr_location

INDEX_CACHE = 256  # shard indices kept per reader (a few KB each)


class ShardReader:
    """Reads rows of one `{grid}/{tap}` feature array into caller-owned `[F, C, H, W]` buffers."""

    def __init__(self, cache: FeatureCache, grid: str, tap: str, node_cache: NodeCache | None = None):
        """`node_cache`: read whole shard files through a node-local copy (cache_schema/node_cache.py)
        instead of in place; the bytes read are the same."""
        self.cache, self.grid, self.tap = cache, grid, tap
        self.node_cache = node_cache
        array = zarr.open_array(zarr_location(cache.root / FEATURES / grid / tap), mode="r")
        self.shape = tuple(int(s) for s in array.shape[1:])  # (C, F, H, W)
        self.dtype = np.dtype(str(array.dtype))
        self.layout = cache.layout(grid, tap)  # read once: the per-segment path needs no metadata I/O
        self.array_root = cache.root / FEATURES / grid / tap
        self.fast = self.layout.zstd_level is None
        self._indices: OrderedDict[int, tuple[tuple[int, int, int], np.ndarray]] = OrderedDict()

    def read_into(self, row: int, out: np.ndarray) -> None:
        """One segment into `out` [F, C, H, W] (C-contiguous, this array's dtype)."""
        c, f, h, w = self.shape
        if out.shape != (f, c, h, w) or out.dtype != self.dtype or not out.flags.c_contiguous:
            raise ValueError(f"buffer {out.shape} {out.dtype} does not fit {(f, c, h, w)} {self.dtype}")
        if not self.fast:
            out[...] = self.cache.read(self.grid, self.tap, row).transpose(1, 0, 2, 3)
            return
        path = sharding.shard_path(self.array_root, self.layout.shard_of(row))
        if self.node_cache is not None:
            return self._read_cached(row, out, path)
        try:  # a local file, or an object read with ranged GETs (one HEAD, one GET per segment)
            source = sharding.open_source(path)
        except FileNotFoundError:  # MissingObject too; never zeros: zarr would read a lost shard as fill
            integrity.require_shard(path, f"row {row} of {self.grid}/{self.tap}", REPAIR)
            raise
        try:
            self._read_row(source, row, out, str(path))
        finally:
            sharding.close_source(source)

    def shard_key(self, row: int) -> str:
        """The shard file of `row`, relative to the feature cache's root (its node-cache key)."""
        path = sharding.shard_path(self.array_root, self.layout.shard_of(row))
        return relative_key(path, self.cache.root).replace(os.sep, "/")

    def prefetch(self, rows) -> None:
        """Start fetching the shards of `rows` into the node cache (no-op without one)."""
        if self.node_cache is not None:
            self.node_cache.prefetch(dict.fromkeys(self.shard_key(r) for r in rows))

    def _read_cached(self, row: int, out: np.ndarray, path) -> None:
        key = self.shard_key(row)
        damaged = False
        for attempt in range(4):
            try:
                local = self.node_cache.fetch(key)
            except FileNotFoundError:  # MissingObject too: never zeros
                integrity.require_shard(path, f"row {row} of {self.grid}/{self.tap}", REPAIR)
                raise
            try:
                fd = os.open(local, os.O_RDONLY)
            except FileNotFoundError:  # evicted by another reader's fill between fetch and open
                continue
            try:
                self._read_row(FileReader(fd), row, out, str(local))
                return
            except integrity.MissingShard:
                raise
            except OSError:  # a damaged cached copy (index checksum, truncation): fetched again once
                if damaged:
                    raise
                damaged = True
                self.node_cache.invalidate(key)
            finally:
                os.close(fd)
        raise OSError(
            f"{self.node_cache.folder}: {key} was evicted again before it could be read; raise data.cache_limit_gb"
        )

    def _index(self, source, shard: int, where: str) -> np.ndarray:
        key = source.identity  # a shard rewritten since is another file (inode, mtime) or object (ETag)
        cached = self._indices.get(shard)
        if cached is not None and cached[0] == key:
            self._indices.move_to_end(shard)
            return cached[1]
        index = sharding.read_index(source, self.layout, where)
        self._indices[shard] = (key, index)
        if len(self._indices) > INDEX_CACHE:
            self._indices.popitem(last=False)
        return index

    def _read_row(self, source, row: int, out: np.ndarray, where: str) -> None:
        layout = self.layout
        index = self._index(source, layout.shard_of(row), where)
        if not sharding.row_written(index, layout, row):
            raise integrity.MissingShard(
                f"{where}: holds no data for row {row} of {self.grid}/{self.tap}; rebuild: {REPAIR}"
            )
        entries = index[layout.entries_of(row)].astype(np.int64)
        chunk_bytes = out[0].nbytes
        if np.any(entries[:, 1] != chunk_bytes):
            raise OSError(
                f"{where}: inner chunks of {sorted(set(entries[:, 1].tolist()))} bytes, expected "
                f"{chunk_bytes}; the shard does not match the array's metadata"
            )
        flat = memoryview(out.reshape(-1).view(np.uint8))
        offsets = entries[:, 0]
        if np.all(offsets == offsets[0] + chunk_bytes * np.arange(len(offsets))):  # the usual case
            source.read_into(flat, int(offsets[0]), where)
            return
        for i, offset in enumerate(offsets.tolist()):
            source.read_into(flat[i * chunk_bytes : (i + 1) * chunk_bytes], offset, where)
