"""The feature cache (docs/architecture.md §2): backbone activations per segment and tap.

```
features/
  artifact.json                 provenance: backbone identity + weights hash, fine-tune checkpoint
                                hash, sampler, preprocessing, dtype, segment store provenance
  features.zarr/                group attrs: schema version, channels, dtype, codec, taps present
    {grid}/{tap}                [N, C, F_lat, H_pat, W_pat]; shard = k consecutive segments (one
                                file; `extract.shard_segments`, group attr `shard_segments`),
                                inner chunk = one latent frame of one segment (one read per
                                segment: cache_schema/sharding.py)
  index.parquet                 segment_id -> (grid, row, split, num_frames)
  prompt_embedding.safetensors  the fixed text embedding, computed once
  done/                         one completion record per extract payload (the segments of one
                                shard, all their taps; cache_schema/records.py), and the index
.partial/                       shards being written (renamed into place when whole)
```

A cache made before shards held several segments (no `shard_segments` attr) has one segment
per shard; it is read and extended as it is (`shard_segments` of the group wins over the
config, so its arrays never mix layouts).

Taps are not part of the provenance: adding a tap to an existing cache computes only the new
(segment, tap) pairs. A grid is named `{F_lat}x{H_pat}x{W_pat}`; rows are those of the
segment store's frame arrays, so one index serves both.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pyarrow as pa
import zarr

from cache_schema.layout import FEATURES

from . import integrity, records, sharding
from .artifact import ArtifactError
from .dtypes import STORAGE_DTYPES  # bfloat16 as uint16 bits, as the latent cache stores it
from .storage import MissingObject, location, zarr_location
from .tables import read_parquet

SCHEMA = FEATURES.name  # the artifact schema is cache_schema/layout.py's
VERSION = FEATURES.version
FEATURES = "features.zarr"
INDEX = "index.parquet"
PROMPT = "prompt_embedding.safetensors"

INDEX_SCHEMA = pa.schema(
    [
        ("segment_id", pa.string()),
        ("grid", pa.string()),
        ("row", pa.int64()),
        ("split", pa.string()),
        ("num_frames", pa.int32()),
    ]
)

CODECS = ("none", "zstd")


def grid_name(latent_frames: int, height: int, width: int) -> str:
    return f"{latent_frames}x{height}x{width}"


def parse_grid(name: str) -> tuple[int, int, int]:
    f, h, w = (int(v) for v in name.split("x"))
    return f, h, w


def item_id(segment_id: str, tap: str) -> str:
    return f"{segment_id}|{tap}"


def split_item_id(item: str) -> tuple[str, str]:
    segment, _, tap = item.rpartition("|")
    return segment, tap


def array_checksum(array: np.ndarray) -> str:
    h = hashlib.sha256(f"{array.shape}{array.dtype}".encode())
    h.update(np.ascontiguousarray(array).data)
    return h.hexdigest()


def _nan_fill(dtype: str):
    """The array's fill value: NaN in the cache dtype (bfloat16's quiet-NaN bits, 0x7FC0, where it
    is stored as uint16), never a value an activation takes."""
    if dtype == "bfloat16":
        return 0x7FC0
    return float("nan") if np.dtype(dtype).kind == "f" else 0


def _compressors(codec: str):
    if codec == "none":
        return None
    if codec == "zstd":
        from zarr.codecs import ZstdCodec

        return [ZstdCodec(level=3)]
    raise ValueError(f"unknown feature codec {codec!r}; choose one of {CODECS}")


class FeatureCache:
    def __init__(self, root):
        """`root`: a folder, or an object-store location (cache_schema/storage `location`)."""
        self.root = location(root)

    # ----------------------------------------------------------------- driver side

    def create_arrays(
        self,
        grids: dict[str, int],
        taps: list[str],
        channels: int,
        dtype: str,
        codec: str = "none",
        shard_segments: int = 1,
    ) -> list[str]:
        """Create missing `{grid}/{tap}` arrays, `shard_segments` segments per shard file (an
        existing cache keeps its own); returns the taps that were new to the cache."""
        group = zarr.open_group(zarr_location(self.root / FEATURES), mode="a")
        attrs = dict(group.attrs)
        if attrs:  # one layout per cache; a cache from before batched shards has one segment each
            shard_segments = int(attrs.get("shard_segments", 1))
        if shard_segments < 1:
            raise ValueError(f"shard_segments={shard_segments} must be at least 1")
        if attrs and (attrs.get("channels") != channels or attrs.get("dtype") != dtype):
            raise ArtifactError(
                f"{self.root / FEATURES}: holds C={attrs.get('channels')} {attrs.get('dtype')} features, "
                f"this run makes C={channels} {dtype}; rerun with force=true to rebuild"
            )
        present = set(attrs.get("taps", []))
        for grid, rows in grids.items():
            f, h, w = parse_grid(grid)
            sub = group.require_group(grid)
            for tap in taps:
                if tap in sub:
                    continue
                sub.create_array(
                    tap,
                    shape=(rows, channels, f, h, w),
                    dtype=STORAGE_DTYPES.get(dtype, dtype),
                    chunks=(1, channels, 1, h, w),
                    shards=(shard_segments, channels, f, h, w),
                    compressors=_compressors(codec),
                    # NaN, never a value an activation takes: zarr leaves out a shard that is all
                    # fill value, and a segment of real zeros must still be a file on disk.
                    fill_value=_nan_fill(dtype),
                )
        new = [t for t in taps if t not in present]
        group.attrs.update(
            {
                "schema": SCHEMA,
                "version": VERSION,
                "channels": channels,
                "dtype": dtype,
                "codec": codec,
                "taps": sorted(present | set(taps)),
                "shard_segments": shard_segments,
            }
        )
        return new

    def write_index(self, table: pa.Table) -> None:
        from .tables import write_table

        write_table(table.cast(INDEX_SCHEMA), self.root / INDEX)

    # ----------------------------------------------------------------- workers

    def layout(self, grid: str, tap: str) -> sharding.ShardLayout:
        """How `{grid}/{tap}`'s shard files are laid out (from the array's metadata)."""
        path = self.root / FEATURES / grid / tap
        return sharding.ShardLayout.from_metadata(json_metadata(path), str(path))

    def writer(self, grid: str, tap: str, shard: int) -> sharding.ShardWriter:
        """A streaming writer of one shard file of `{grid}/{tap}` (cache_schema/sharding.py)."""
        return sharding.ShardWriter(
            self.root, self.root / FEATURES / grid / tap, shard, self.layout(grid, tap), f"{grid}.{tap}.{shard}"
        )

    def check_row(self, grid: str, tap: str, array: np.ndarray) -> np.ndarray:
        """A segment's activation `[C, F, H, W]` in the array's storage dtype, shape checked."""
        target = zarr.open_array(zarr_location(self.root / FEATURES / grid / tap), mode="r")
        if tuple(array.shape) != tuple(target.shape[1:]):
            raise ValueError(f"feature {tap} for grid {grid} has shape {array.shape}, expected {target.shape[1:]}")
        if target.dtype == np.uint16 and array.dtype != np.uint16:  # a bfloat16 cache takes its bits only
            raise ValueError(f"{tap}/{grid}: a bfloat16 cache stores uint16 bits, got {array.dtype}")
        return np.ascontiguousarray(array.astype(target.dtype, copy=False))

    def write(self, grid: str, tap: str, row: int, array: np.ndarray) -> str:
        """Write one segment `[C, F, H, W]` into its shard, durably; returns its checksum. The
        other segments of the shard are kept (copied); extract streams whole shards instead
        (`writer`). A damaged old shard is replaced, never merged into."""
        array = self.check_row(grid, tap, array)
        layout = self.layout(grid, tap)
        writer = self.writer(grid, tap, layout.shard_of(row))
        try:
            writer.add_row(row, array.transpose(1, 0, 2, 3))
            writer.keep_rows_from_existing()
            writer.commit()
        except BaseException:
            writer.abort()
            raise
        return array_checksum(array)

    def shard_stamps(self, grid: str, tap: str, row: int) -> list[list]:
        """The size/mtime stamp of the shard file holding `row` (for its completion record)."""
        shard = self.shard_path(grid, tap, row)
        return [records.stamp(self.root, shard)] if shard.exists() else []

    # ----------------------------------------------------------------- readers

    def require_row(self, grid: str, tap: str, row: int) -> None:
        """MissingShard unless `row` of `{grid}/{tap}` is on disk: its shard file exists and its
        index holds the row (zarr alone would return the fill value for either loss)."""
        layout = self.layout(grid, tap)
        path = sharding.shard_path(self.root / FEATURES / grid / tap, layout.shard_of(row))
        what = f"row {row} of {grid}/{tap}"
        integrity.require_shard(path, what, REPAIR)
        try:
            source = sharding.open_source(path)
        except (FileNotFoundError, MissingObject):  # removed since the check: the same refusal
            integrity.require_shard(path, what, REPAIR)
            raise
        try:
            index = sharding.read_index(source, layout, str(path))
        finally:
            sharding.close_source(source)
        if not sharding.row_written(index, layout, row):
            raise integrity.MissingShard(
                f"{path}: holds no data for {what} (never written, or lost); rebuild: {REPAIR}"
            )

    def read(self, grid: str, tap: str, row: int) -> np.ndarray:
        """One segment's activation `[C, F_lat, H_pat, W_pat]`, through zarr. A segment that is
        not on disk is an error naming it (never the fill value)."""
        self.require_row(grid, tap, row)
        return np.asarray(zarr.open_array(zarr_location(self.root / FEATURES / grid / tap), mode="r")[row])

    def attrs(self) -> dict:
        return dict(zarr.open_group(zarr_location(self.root / FEATURES), mode="r").attrs)

    def taps(self) -> list[str]:
        return list(self.attrs().get("taps", []))

    def index(self) -> pa.Table:
        integrity.check_table(self.root / INDEX)  # size and mtime as recorded when extract finished
        return read_parquet(self.root / INDEX).cast(INDEX_SCHEMA)

    def shard_path(self, grid: str, tap: str, row: int):
        """The shard file holding `row` (zarr v3 default chunk keys)."""
        return sharding.shard_path(self.root / FEATURES / grid / tap, self.layout(grid, tap).shard_of(row))


REPAIR = "python -m pipeline run stage=extract"


def json_metadata(array_root) -> dict:
    """A zarr v3 array's `zarr.json` (read directly: the readers of every row need it, cheaply)."""
    try:
        return json.loads((location(array_root) / "zarr.json").read_text())
    except (OSError, ValueError, MissingObject) as exc:
        raise ArtifactError(f"{array_root}/zarr.json: unreadable ({exc}); rebuild: {REPAIR} force=true") from None
