"""The feature cache (docs/architecture.md §2): backbone activations per segment and tap.

```
features/
  artifact.json                 provenance: backbone identity + weights hash, fine-tune checkpoint
                                hash, sampler, preprocessing, dtype, segment store provenance
  features.zarr/                group attrs: schema version, channels, dtype, codec, taps present
    {grid}/{tap}                [N, C, F_lat, H_pat, W_pat]; shard = one segment (one object on
                                disk, one read), inner chunk = one latent frame
  index.parquet                 segment_id -> (grid, row, split, num_frames)
  prompt_embedding.safetensors  the fixed text embedding, computed once
  done/                         one completion record per extract payload (k segments, all their
                                taps; cache_schema/records.py), and the completion index
```

Taps are not part of the provenance: adding a tap to an existing cache computes only the new
(segment, tap) pairs. A grid is named `{F_lat}x{H_pat}x{W_pat}`; rows are those of the
segment store's frame arrays, so one index serves both.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import zarr

from cache_schema.layout import FEATURES

from . import integrity, records
from .artifact import ArtifactError
from .dtypes import STORAGE_DTYPES  # bfloat16 as uint16 bits, as the latent cache stores it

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
    def __init__(self, root: str | Path):
        self.root = Path(root)

    # ----------------------------------------------------------------- driver side

    def create_arrays(
        self, grids: dict[str, int], taps: list[str], channels: int, dtype: str, codec: str = "none"
    ) -> list[str]:
        """Create missing `{grid}/{tap}` arrays; returns the taps that were new to the cache."""
        group = zarr.open_group(self.root / FEATURES, mode="a")
        attrs = dict(group.attrs)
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
                    shards=(1, channels, f, h, w),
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
            }
        )
        return new

    def write_index(self, table: pa.Table) -> None:
        from .tables import write_table

        write_table(table.cast(INDEX_SCHEMA), self.root / INDEX)

    # ----------------------------------------------------------------- workers

    def write(self, grid: str, tap: str, row: int, array: np.ndarray) -> str:
        """Write one segment's shard whole and durably (fsynced with its folders); returns its checksum.

        A shard left damaged by an earlier run (truncated, bad index) is deleted first: zarr would
        otherwise read it back to merge into, and fail on it forever."""
        target = zarr.open_array(self.root / FEATURES / grid / tap, mode="r+")
        if tuple(array.shape) != tuple(target.shape[1:]):
            raise ValueError(f"feature {tap} for grid {grid} has shape {array.shape}, expected {target.shape[1:]}")
        if target.dtype == np.uint16 and array.dtype != np.uint16:  # a bfloat16 cache takes its bits only
            raise ValueError(f"{tap}/{grid}: a bfloat16 cache stores uint16 bits, got {array.dtype}")
        array = np.ascontiguousarray(array.astype(target.dtype, copy=False))
        shard = self.shard_path(grid, tap, row)
        default_keys = self._default_keys(target)
        if default_keys:
            integrity.remove_shard(shard)
        target[row] = array
        if default_keys:
            if not shard.exists():
                raise ValueError(
                    f"{shard}: zarr wrote no shard (every value equals the array's fill value "
                    f"{target.fill_value}); such features cannot be told from a lost shard"
                )
            integrity.fsync_path(shard, up_to=self.root / FEATURES / grid / tap)
        return array_checksum(array)

    def shard_stamps(self, grid: str, tap: str, row: int) -> list[list]:
        """The size/mtime stamp of one segment's shard file (for its completion record)."""
        shard = self.shard_path(grid, tap, row)
        return [records.stamp(self.root, shard)] if shard.exists() else []

    @staticmethod
    def _default_keys(array) -> bool:
        """Whether shard files sit where `shard_path` says (zarr v3 default keys, '/' separator)."""
        keys = array.metadata.to_dict().get("chunk_key_encoding", {})
        return keys.get("name") == "default" and keys.get("configuration", {}).get("separator", "/") == "/"

    # ----------------------------------------------------------------- readers

    def read(self, grid: str, tap: str, row: int) -> np.ndarray:
        """One segment's activation `[C, F_lat, H_pat, W_pat]` (one shard, one read). A missing
        shard is an error naming it (zarr alone would return the fill value: zeros)."""
        array = zarr.open_array(self.root / FEATURES / grid / tap, mode="r")
        if self._default_keys(array):
            integrity.require_shard(
                self.shard_path(grid, tap, row), f"row {row} of {grid}/{tap}", "python -m pipeline run stage=extract"
            )
        elif array.nchunks_initialized == 0:
            raise integrity.MissingShard(
                f"{self.root / FEATURES / grid / tap}: holds no shard at all; rebuild: "
                "python -m pipeline run stage=extract"
            )
        return np.asarray(array[row])

    def attrs(self) -> dict:
        return dict(zarr.open_group(self.root / FEATURES, mode="r").attrs)

    def taps(self) -> list[str]:
        return list(self.attrs().get("taps", []))

    def index(self) -> pa.Table:
        integrity.check_table(self.root / INDEX)  # size and mtime as recorded when extract finished
        return pq.read_table(self.root / INDEX).cast(INDEX_SCHEMA)

    def shard_path(self, grid: str, tap: str, row: int) -> Path:
        """The file holding one segment's shard (default zarr v3 chunk key encoding)."""
        f, h, w = parse_grid(grid)
        return self.root / FEATURES / grid / tap / "c" / str(row) / "0" / "0" / "0" / "0"
