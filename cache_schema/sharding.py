"""The feature cache's shard files, read and written without zarr's codec pipeline.

A feature array `{grid}/{tap}` is `[N, C, F, H, W]`; one shard file holds `k` consecutive
segments (rows), its inner chunks are one latent frame of one segment `[1, C, 1, H, W]`. The
file is the zarr v3 `sharding_indexed` format, so zarr reads it like any shard it wrote:

```
c/{row // k}/0/0/0/0:   chunk bytes … | index: k·F × (offset, nbytes) uint64 LE | crc32c(index) u32 LE
```

Index entry `i = (row % k)·F + f` locates frame f of that row; `(2^64-1, 2^64-1)` marks a chunk
never written. A chunk's bytes are the `bytes` codec's little-endian C-order `[C, H, W]`,
optionally one zstd frame (the array's `zstd` compressor).

Why by hand. The writer streams: an extract worker that owns the k segments of a shard appends
each segment's chunks as soon as its sampling pass ends, to a temporary file outside the zarr
array, and renames it into place once the shard is whole — memory stays at one segment's
activations per tap (zarr would need all k rows in memory for one shard write, k × taps × 81 MB),
a kill leaves no half shard where a reader looks, and the shard is one file. The reader fetches
one segment with one `preadv` into the caller's buffer (benchmarks/cache_read.py). Tests check
zarr reads every file written here bit for bit like the writer's input.

Rows. `allocate_rows` says which rows of a grid each planned item writes, so that no two items
ever share a shard file (decode plans the segment store with it; encode's latent shards follow).
"""

from __future__ import annotations

import sys
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import integrity
from .storage import FileReader, MissingObject, ObjectPath, RangeReader, locate, location, storage_for

EMPTY = 2**64 - 1  # an index entry of an inner chunk that was never written (reads as fill_value)
INDEX_ENTRY_BYTES = 16  # (offset, nbytes), uint64 each
CRC_BYTES = 4
PARTIAL_DIR = ".partial"  # under the artifact root: shards being written (never inside the zarr array)


class ShardFormatError(ValueError):
    """An array whose shards this module cannot read or write (another chunking or codec)."""


def _crc32c(data: bytes) -> int:
    import google_crc32c  # zarr's own dependency for its crc32c codec

    return int(google_crc32c.value(data))


@dataclass(frozen=True)
class ShardLayout:
    """What the array metadata says about its shard files."""

    rows_per_shard: int  # k segments per file
    frames: int  # F: inner chunks per row
    chunk_shape: tuple[int, int, int]  # (C, H, W) of one inner chunk
    itemsize: int
    zstd_level: int | None  # None: raw bytes
    zstd_checksum: bool = False

    @property
    def chunk_nbytes(self) -> int:
        c, h, w = self.chunk_shape
        return c * h * w * self.itemsize

    @property
    def chunks_per_shard(self) -> int:
        return self.rows_per_shard * self.frames

    @property
    def index_nbytes(self) -> int:
        return INDEX_ENTRY_BYTES * self.chunks_per_shard + CRC_BYTES

    def shard_of(self, row: int) -> int:
        return row // self.rows_per_shard

    def entries_of(self, row: int) -> slice:
        """The index entries of one row's F inner chunks."""
        first = (row % self.rows_per_shard) * self.frames
        return slice(first, first + self.frames)

    @classmethod
    def from_metadata(cls, metadata: dict, where: str) -> ShardLayout:
        """The layout of a `[N, C, F, H, W]` array, or ShardFormatError saying what differs."""
        shape = list(metadata.get("shape", []))
        grid = metadata.get("chunk_grid", {}).get("configuration", {}).get("chunk_shape", [])
        codecs = metadata.get("codecs") or []
        keys = metadata.get("chunk_key_encoding", {})
        problem = None
        if len(shape) != 5 or len(grid) != 5:
            problem = f"shape {shape} / shard shape {grid} is not [N, C, F, H, W]"
        elif len(codecs) != 1 or codecs[0].get("name") != "sharding_indexed":
            problem = f"codecs {[c.get('name') for c in codecs]} are not one sharding_indexed codec"
        elif keys.get("name") != "default" or keys.get("configuration", {}).get("separator", "/") != "/":
            problem = f"chunk key encoding {keys} is not zarr's default '/'"
        if problem is None:
            config = codecs[0].get("configuration", {})
            inner = config.get("codecs", [])
            _, c, f, h, w = shape
            zstd = None
            if len(inner) == 2 and inner[1].get("name") == "zstd":
                zstd = inner[1].get("configuration", {})
                inner = inner[:1]
            if list(grid[1:]) != [c, f, h, w]:
                problem = f"shard shape {grid} does not hold whole segments of {[c, f, h, w]}"
            elif list(config.get("chunk_shape", [])) != [1, c, 1, h, w]:
                problem = f"inner chunk {config.get('chunk_shape')} is not one latent frame [1, {c}, 1, {h}, {w}]"
            elif len(inner) != 1 or inner[0].get("name") != "bytes":
                problem = f"inner codecs {[x.get('name') for x in config.get('codecs', [])]} are not bytes[, zstd]"
            elif inner[0].get("configuration", {}).get("endian", "little") != "little":
                problem = "inner chunks are big-endian"
            elif [x.get("name") for x in config.get("index_codecs", [])] != ["bytes", "crc32c"]:
                problem = f"index codecs {config.get('index_codecs')} are not bytes + crc32c"
            elif config.get("index_location", "end") != "end":
                problem = "the shard index is not at the end of the file"
        if problem is not None:
            raise ShardFormatError(
                f"{where}: {problem}; rebuild the cache: python -m pipeline run stage=extract force=true"
            )
        dtype = metadata.get("data_type")
        if dtype not in ("float16", "uint16", "float32"):  # what the cache writes (bfloat16 as uint16 bits)
            raise ShardFormatError(f"{where}: data type {dtype!r} is not one the feature cache writes")
        itemsize = np.dtype(dtype).itemsize
        return cls(
            rows_per_shard=int(grid[0]),
            frames=int(f),
            chunk_shape=(int(c), int(h), int(w)),
            itemsize=itemsize,
            zstd_level=None if zstd is None else int(zstd.get("level", 0)),
            zstd_checksum=bool(zstd.get("checksum", False)) if zstd is not None else False,
        )


def shard_path(array_root, shard: int) -> Path | ObjectPath:
    """The file of shard `shard` of a 5-d array (zarr v3 default chunk keys)."""
    return location(array_root) / "c" / str(int(shard)) / "0" / "0" / "0" / "0"


# A shard is read through a "source" (`Storage.open_reader`): an open local file (one `pread` per
# range), or an object on a store (one ranged GET per range, `Storage.read_range`). Both say their
# size and an `identity` that changes when the file is replaced (inode, size, mtime on disk; size,
# ETag on a store), which is what a reader's cache of shard indices is keyed by.


def open_source(path) -> FileReader | RangeReader:
    """A source for the shard at `path`; FileNotFoundError (`MissingObject` too) when it is
    missing. Close it with `close_source`: a local one holds a descriptor."""
    storage, key = locate(path)
    return storage.open_reader(key)


def close_source(source) -> None:
    source.close()


def read_index(fd, layout: ShardLayout, where: str) -> np.ndarray:
    """The shard index `[k·F, 2]` (offset, nbytes) of an open shard file (a descriptor, or a source),
    its crc32c checked."""
    source = FileReader(fd) if isinstance(fd, int) else fd
    size = source.size
    if size < layout.index_nbytes:
        raise OSError(f"{where}: {size} bytes is too short for a shard of {layout.chunks_per_shard} chunks; re-extract")
    raw = source.pread(layout.index_nbytes, size - layout.index_nbytes)
    if _crc32c(raw[:-CRC_BYTES]) != int.from_bytes(raw[-CRC_BYTES:], "little"):
        raise OSError(f"{where}: shard index checksum mismatch (damaged file); re-extract")
    index = np.frombuffer(raw[:-CRC_BYTES], dtype="<u8").reshape(layout.chunks_per_shard, 2)
    data_end = size - layout.index_nbytes
    written = ~((index[:, 0] == EMPTY) & (index[:, 1] == EMPTY))
    if np.any(index[written, 0] + index[written, 1] > data_end):
        raise OSError(f"{where}: its index points past the data (truncated or damaged file); re-extract")
    return index


def row_written(index: np.ndarray, layout: ShardLayout, row: int) -> bool:
    """Whether every inner chunk of `row` is in the shard (a row is written whole or not at all)."""
    entries = index[layout.entries_of(row)]
    return not bool(np.any((entries[:, 0] == EMPTY) & (entries[:, 1] == EMPTY)))


class ShardWriter:
    """Streams the rows of one shard file into a temporary file; `commit` puts it in place.

    Rows are added whole (`add_row`, `[F, C, H, W]` in the array's dtype); `keep_rows_from_existing`
    copies, byte for byte, the rows of the shard file now in place that were not added (a shard
    rewritten for one failed segment keeps the others). Nothing is visible at the shard's path
    until `commit`, which fsyncs the file and renames it over the old one (a reader sees the old
    shard or the new, never a mix); `abort` (or a kill) leaves only a temporary file in
    `<artifact>/.partial/`, removed by the next writer of that shard.

    On an object store there is no rename: the shard is staged on node-local scratch
    (`scratch_dir()`) and `commit` uploads it whole with one `put_file` (one PUT, or a multipart
    upload that becomes visible only when it completes), so no partial shard is ever visible under
    its final key; a kill leaves only the local file, removed by the next writer on that node.
    """

    def __init__(self, artifact_root, array_root, shard: int, layout: ShardLayout, tag: str):
        if sys.byteorder != "little":
            raise ShardFormatError("the feature cache is written on little-endian hosts only")
        self.array_root, self.shard, self.layout = location(array_root), int(shard), layout
        self.path = shard_path(self.array_root, self.shard)
        self.rows = range(self.shard * layout.rows_per_shard, (self.shard + 1) * layout.rows_per_shard)
        self.storage, self.key = locate(self.path)
        partial = scratch_dir(artifact_root)  # on disk `<artifact>/.partial`: the commit is a rename
        partial.mkdir(parents=True, exist_ok=True)
        prefix = tag.replace("/", "_") + "."
        for stale in partial.glob(prefix + "*"):  # an earlier writer of this shard that was killed
            stale.unlink(missing_ok=True)
        self.tmp = partial / f"{prefix}{uuid.uuid4().hex}"
        self.file = open(self.tmp, "wb")  # noqa: SIM115 — closed by commit/abort
        self.index = np.full((layout.chunks_per_shard, 2), EMPTY, dtype="<u8")
        self.offset = 0
        self._zstd = None
        if layout.zstd_level is not None:
            from numcodecs.zstd import Zstd

            self._zstd = Zstd(level=layout.zstd_level, checksum=layout.zstd_checksum)

    def _append(self, entry: int, data) -> None:
        self.file.write(data)
        self.index[entry] = (self.offset, len(data))
        self.offset += len(data)

    def add_row(self, row: int, frames_first: np.ndarray) -> None:
        """One segment, `[F, C, H, W]`, C-contiguous, the array's dtype."""
        f = self.layout.frames
        if frames_first.shape != (f, *self.layout.chunk_shape) or frames_first.dtype.itemsize != self.layout.itemsize:
            raise ValueError(
                f"{self.path}: row {row} is {frames_first.shape} {frames_first.dtype}, expected "
                f"{(f, *self.layout.chunk_shape)} of {self.layout.itemsize}-byte values"
            )
        if row not in self.rows:
            raise ValueError(
                f"{self.path}: row {row} is not in this shard (rows {self.rows.start}..{self.rows.stop - 1})"
            )
        frames_first = np.ascontiguousarray(frames_first).astype(frames_first.dtype.newbyteorder("<"), copy=False)
        first = self.layout.entries_of(row).start
        for i in range(f):
            chunk = memoryview(frames_first[i].reshape(-1).view(np.uint8))
            self._append(first + i, chunk if self._zstd is None else self._zstd.encode(chunk))

    def written_rows(self) -> list[int]:
        return [row for row in self.rows if row_written(self.index, self.layout, row)]

    def keep_rows_from_existing(self, rows: list[int] | None = None) -> list[int]:
        """Copy rows of the shard now in place that this writer did not add (all of them, or only
        `rows`); returns the rows copied. A missing or damaged old shard copies nothing."""
        try:
            source = open_source(self.path)
        except (FileNotFoundError, MissingObject):
            return []
        copied = []
        try:
            try:
                old = read_index(source, self.layout, str(self.path))
            except OSError:
                return []
            wanted = self.rows if rows is None else rows
            have = set(self.written_rows())
            for row in wanted:
                if row in have or not row_written(old, self.layout, row):
                    continue
                for entry in range(self.layout.entries_of(row).start, self.layout.entries_of(row).stop):
                    offset, nbytes = (int(v) for v in old[entry])
                    data = bytearray(nbytes)
                    source.read_into(memoryview(data), offset, str(self.path))
                    self._append(entry, data)
                copied.append(row)
        finally:
            close_source(source)
        return copied

    def commit(self) -> None:
        """Index and crc32c at the end, fsync, rename into place, fsync the folders."""
        raw = self.index.tobytes()
        self.file.write(raw)
        self.file.write(_crc32c(raw).to_bytes(CRC_BYTES, "little"))
        self.file.close()
        try:  # on disk fsynced and renamed in; on an object store one upload of the whole file
            self.storage.put_file(self.key, self.tmp)
        finally:
            self.tmp.unlink(missing_ok=True)  # the scratch copy of an upload
        integrity.fsync_path(self.path, up_to=self.array_root)  # the new folders' entries, on disk

    def abort(self) -> None:
        if not self.file.closed:
            self.file.close()
        self.tmp.unlink(missing_ok=True)


def scratch_dir(artifact_root) -> Path:
    """Where shards are staged before their commit (`Storage.work_folder`): `<artifact>/.partial`
    on disk, so the commit is a rename; for an object store, node-local scratch
    (`storage.scratch_root()`: `$VIDIHAND_SCRATCH`, a node's own disk, else the system's
    temporary folder), one subfolder per artifact location, so two artifacts' writers never clear
    each other's files. It holds at most the shards being written at once (one per extract actor
    and tap)."""
    return storage_for(artifact_root).work_folder(PARTIAL_DIR)


# --------------------------------------------------------------------------- row allocation
# Which rows of a grid's arrays each planned item writes. decode plans the segment store's rows
# with it (stages/decode.py) and encode's latent shards follow them, so its rule is part of both
# stores' bytes: tests/test_decode_plan.py pins it.


@dataclass(frozen=True)
class SegmentRun:
    """Segments `first … first + len(rows) - 1` of one sequence (its position in the planned list),
    written at `rows` of its grid."""

    sequence: int
    first: int
    rows: tuple[int, ...]


@dataclass(frozen=True)
class RowItem:
    """One work item's rows: its runs, all on `grid` ("" for a sequence without a whole segment)."""

    grid: str
    runs: tuple[SegmentRun, ...]


def allocate_rows(
    sequences: list[tuple[str, int]], shard: int, per_item: int, next_row: dict[str, int]
) -> tuple[list[RowItem], dict[str, int]]:
    """Items and their rows for sequences of (grid, whole segments), continuing `next_row`'s counters.

    With `shard` = k = 1, a sequence is cut into items of at most `per_item` segments, rows
    consecutive per grid. With k > 1 an item is one shard of k rows: a long sequence is cut
    into runs of k segments and consecutive short ones of one grid are grouped until the next
    would overflow k. Each item's rows start at a multiple of k (the counter advances by k per
    item), so no two items ever write one shard file; a shard of fewer than k segments leaves
    rows nobody indexes (no bytes on disk). A sequence of no whole segment is an item of its own
    with no rows, emitted where it comes (the worker reports its problem), so with k > 1 it
    precedes the group still being filled.

    Args:
        sequences: per planned sequence, (its grid, its number of whole segments).
        shard: k, segments per shard file.
        per_item: most segments of one item when k = 1.
        next_row: {grid: first free row} before these sequences (the parts of a composed
            dataset share it); not modified.

    Returns:
        (the items in plan order, the counters after them).
    """
    counters = dict(next_row)
    items: list[RowItem] = []
    group: list[tuple[int, int, int]] = []  # (sequence, first segment, count) of the shard being filled

    def flush() -> None:
        if not group:
            return
        grid = sequences[group[0][0]][0]
        at = counters.get(grid, 0)
        counters[grid] = at + shard
        runs = []
        for index, first, count in group:
            runs.append(SegmentRun(index, first, tuple(range(at, at + count))))
            at += count
        items.append(RowItem(grid, tuple(runs)))
        group.clear()

    for index, (grid, count) in enumerate(sequences):
        if count <= 0:
            items.append(RowItem("", (SegmentRun(index, 0, ()),)))
            continue
        if shard > 1:
            for first in range(0, count, shard):
                n = min(count, first + shard) - first
                if group and (sequences[group[0][0]][0] != grid or sum(c for _, _, c in group) + n > shard):
                    flush()
                group.append((index, first, n))
            continue
        for first in range(0, count, per_item):
            n = min(count, first + per_item) - first
            at = counters.get(grid, 0)
            counters[grid] = at + n
            items.append(RowItem(grid, (SegmentRun(index, first, tuple(range(at, at + n))),)))
    flush()
    return items, counters
