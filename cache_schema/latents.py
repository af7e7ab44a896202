"""The latent cache (docs/architecture.md §2): what fine-tuning reads instead of running the VAE encoder.

```
latents/
  artifact.json                 provenance: VAE identity, segment store + overlay targets provenance
                                (or, with encode.targets=render, the in-memory renderer's settings),
                                kinds, splits, dtype (float32 | float16 | bfloat16, stored as uint16 bits)
  latents.zarr/{grid}/control   [N, 16, F_lat, H_lat, W_lat]  norm(E(input clip)): the reactive half of
                                the VACE context (docs/conventions.md: mask all ones, the whole clip edited)
  latents.zarr/{grid}/{kind}    [N, 16, F_lat, H_lat, W_lat]  norm(E(overlay target)), kind = skeleton | mesh:
                                the flow-matching x0
  latents.zarr/{grid}/inactive  [1, 16, F_lat, H_lat, W_lat]  norm(E(all-zero clip)): the inactive half, the
                                same for every clip of a grid, stored once
  index.parquet                 segment_id -> (grid, row, dataset, split, kinds)
  prompt_embedding.safetensors  the fixed text embedding fine-tuning conditions on
  done/<segment_id>.json        one record per segment; done/grid:<grid>.json one per inactive half
```

The 96-channel VACE context of a segment is `cat([inactive, control, ones(64)])` (`vace_context`);
storing its two non-trivial parts instead of all 96 channels makes the cache 3x smaller
(16 + 16 of 96 channels per segment) and changes no value. A grid is named
`{F_lat}x{H_lat}x{W_lat}` (H_lat = H_pad / 8); rows are the segment store's rows, so one
index serves both, and no two workers write the same shard.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pyarrow as pa
import zarr

from cache_schema.layout import LATENTS
from vidihand.conventions import OVERLAY_KINDS

from . import integrity
from .artifact import ArtifactError
from .dtypes import CACHE_DTYPES, STORAGE_DTYPES, from_bfloat16_bits, to_bfloat16_bits  # noqa: F401
from .storage import location, zarr_location
from .tables import read_parquet

SCHEMA = LATENTS.name  # the artifact schema is cache_schema/layout.py's
VERSION = LATENTS.version
LATENTS = "latents.zarr"
INDEX = "index.parquet"
PROMPT = "prompt_embedding.safetensors"
CONTROL = "control"
INACTIVE = "inactive"
KINDS = OVERLAY_KINDS  # one latent array per overlay target kind
LATENT_CHANNELS = 16  # Wan VAE z_dim
MASK_CHANNELS = 64  # VACE mask: the 8x8 pixel cell of each latent, all "generate"
DTYPES = CACHE_DTYPES  # bfloat16 is stored as uint16 bits (cache_schema/dtypes.py); readers get float32


INDEX_SCHEMA = pa.schema(
    [
        ("segment_id", pa.string()),
        ("grid", pa.string()),
        ("row", pa.int64()),
        ("dataset", pa.string()),
        ("split", pa.string()),
        ("kinds", pa.list_(pa.string())),
    ]
)


def grid_name(latent_frames: int, height: int, width: int) -> str:
    return f"{latent_frames}x{height}x{width}"


def parse_grid(name: str) -> tuple[int, int, int]:
    f, h, w = (int(v) for v in name.split("x"))
    return f, h, w


def inactive_item_id(grid: str) -> str:
    """The work item that encodes a grid's inactive half (no segment id contains ':')."""
    return f"grid:{grid}"


def array_checksum(array: np.ndarray) -> str:
    h = hashlib.sha256(f"{array.shape}{array.dtype}".encode())
    h.update(np.ascontiguousarray(array).data)
    return h.hexdigest()


def vace_context(inactive: np.ndarray, control: np.ndarray) -> np.ndarray:
    """[16, F, H, W] inactive + [16, F, H, W] control -> the VACE context [96, F, H, W] float32
    (the layout of `vidihand.backbone.VaceContextBuilder`: inactive, reactive, 64 mask ones)."""
    masks = np.ones((MASK_CHANNELS, *control.shape[1:]), dtype=np.float32)
    return np.concatenate([inactive.astype(np.float32), control.astype(np.float32), masks], axis=0)


class LatentCache:
    def __init__(self, root: str | Path):
        self.root = location(root)

    # ----------------------------------------------------------------- driver side

    def create_arrays(
        self, grids: dict[str, int], kinds: list[str], dtype: str = "float32", shard_segments: int = 1
    ) -> None:
        """Create (or reopen) control / kind arrays with `rows` segments per grid and the
        one-row inactive array; idempotent. With `shard_segments` = k > 1 the per-segment arrays
        hold k segments per shard file (rows aligned with the segment store's shards)."""
        if dtype not in DTYPES:
            raise ValueError(f"latent dtype must be one of {DTYPES}, got {dtype!r}")
        unknown = sorted(set(kinds) - set(KINDS))
        if unknown:
            raise ValueError(f"unknown overlay kind(s) {unknown}; known: {list(KINDS)}")
        group = zarr.open_group(zarr_location(self.root / LATENTS), mode="a")
        for grid, rows in grids.items():
            f, h, w = parse_grid(grid)
            sub = group.require_group(grid)
            for name, n in [(CONTROL, rows), (INACTIVE, 1)] + [(k, rows) for k in kinds]:
                shape = (n, LATENT_CHANNELS, f, h, w)
                stored = STORAGE_DTYPES[dtype]
                per_shard = shard_segments if name != INACTIVE else 1
                have = int(sub[name].shards[0]) if name in sub and sub[name].shards else 1
                if name in sub and have != per_shard:
                    raise ArtifactError(
                        f"{self.root / LATENTS}/{grid}/{name}: holds {have} segment(s) per shard, the segment "
                        f"store's layout needs {per_shard}; rerun stage=encode with force=true to rebuild it"
                    )
                if name in sub:
                    if tuple(sub[name].shape) != shape or str(sub[name].dtype) != stored:
                        raise ArtifactError(
                            f"{self.root / LATENTS}/{grid}/{name}: has {sub[name].shape} "
                            f"{sub[name].dtype}, the plan needs {shape} {dtype}; rerun with force=true"
                        )
                    continue
                sub.create_array(
                    name,
                    shape=shape,
                    dtype=stored,
                    chunks=(1, LATENT_CHANNELS, f, h, w),
                    shards=(per_shard, LATENT_CHANNELS, f, h, w) if per_shard > 1 else None,
                    fill_value=0,
                    attributes={"dtype": dtype},
                )  # one chunk = one segment's latents: one object, one read
        group.attrs.update({"schema": SCHEMA, "version": VERSION, "dtype": dtype, "kinds": sorted(kinds)})

    def write_index(self, table: pa.Table) -> None:
        from .tables import write_table

        write_table(table.cast(INDEX_SCHEMA), self.root / INDEX)

    # ----------------------------------------------------------------- workers

    def write(self, grid: str, name: str, row: int, array: np.ndarray) -> str:
        """Write one [16, F, H, W] latent (`name` = control, inactive or a kind); returns its checksum."""
        target = zarr.open_array(zarr_location(self.root / LATENTS / grid / name), mode="r+")
        if tuple(array.shape) != tuple(target.shape[1:]):
            raise ValueError(f"latent {name} for grid {grid} has shape {array.shape}, expected {target.shape[1:]}")
        if target.attrs.get("dtype") == "bfloat16":
            bits = to_bfloat16_bits(np.asarray(array, dtype=np.float32))
            self._write_whole(grid, name, target, {row}, row, bits)
            return array_checksum(from_bfloat16_bits(bits))  # what `read` returns
        array = np.ascontiguousarray(np.asarray(array).astype(target.dtype, copy=False))
        self._write_whole(grid, name, target, {row}, row, array)
        return array_checksum(array)

    def _write_whole(self, grid: str, name: str, target, rows: set[int], at, value) -> None:
        """`target[at] = value` for rows whose shard (or chunk) files this item owns whole: each
        file is removed first (a damaged one is replaced, never patched), always stored (even all
        zeros: a reader takes a missing file for a lost one) and fsynced."""
        folder = self.root / LATENTS / grid / name
        files = sorted({integrity.shard_file(folder, target, row) for row in rows})
        for path in files:
            integrity.remove_shard(path)
        with zarr.config.set({"array.write_empty_chunks": True}):  # read when an array is opened
            zarr.open_array(zarr_location(folder), mode="r+")[at] = value
        for path in files:
            integrity.ensure_shard(path, target)
            integrity.fsync_path(path, up_to=folder)

    def write_rows(self, grid: str, name: str, rows: dict[int, np.ndarray]) -> dict[int, str]:
        """Write several segments' latents `{row: [16, F, H, W]}` of one shard in one zarr write;
        returns {row: checksum of what `read` gives back}."""
        target = zarr.open_array(zarr_location(self.root / LATENTS / grid / name), mode="r+")
        order = sorted(rows)
        first, last = order[0], order[-1] + 1
        bfloat16 = target.attrs.get("dtype") == "bfloat16"
        block = np.zeros((last - first, *target.shape[1:]), dtype=target.dtype)  # holes: fill, not stored
        for row in order:
            if tuple(rows[row].shape) != tuple(target.shape[1:]):
                raise ValueError(
                    f"latent {name} for grid {grid} has shape {rows[row].shape}, expected {target.shape[1:]}"
                )
            value = np.asarray(rows[row], dtype=np.float32)
            block[row - first] = to_bfloat16_bits(value) if bfloat16 else value.astype(target.dtype)
        self._write_whole(grid, name, target, set(order), slice(first, last), block)
        decoded = from_bfloat16_bits(block) if bfloat16 else block
        return {row: array_checksum(np.ascontiguousarray(decoded[row - first])) for row in order}

    def stamps(self, grid: str, names: list[str], rows: list[int]) -> list[list]:
        """Size/mtime stamps of the files holding `rows` of each named array (for a record)."""
        from .records import stamp

        files = set()
        for name in names:
            folder = self.root / LATENTS / grid / name
            array = zarr.open_array(zarr_location(folder), mode="r")
            files |= {integrity.shard_file(folder, array, row) for row in rows}
        return [stamp(self.root, path) for path in sorted(files) if path.exists()]

    # ----------------------------------------------------------------- readers

    def read(self, grid: str, name: str, row: int) -> np.ndarray:
        """One stored latent [16, F_lat, H_lat, W_lat] in the cache's dtype (float32 for bfloat16)."""
        array = zarr.open_array(zarr_location(self.root / LATENTS / grid / name), mode="r")
        integrity.require_shard(
            integrity.shard_file(self.root / LATENTS / grid / name, array, row),
            f"row {row} of {self.root.name}/{LATENTS}/{grid}/{name}",
            integrity.repair_command(self.root, "python -m pipeline run stage=encode"),
        )
        if array.attrs.get("dtype") == "bfloat16":
            return from_bfloat16_bits(np.asarray(array[row]))
        return np.asarray(array[row])

    def read_context(self, grid: str, row: int) -> np.ndarray:
        """The segment's full VACE context [96, F_lat, H_lat, W_lat] float32."""
        return vace_context(self.read(grid, INACTIVE, 0), self.read(grid, CONTROL, row))

    def attrs(self) -> dict:
        return dict(zarr.open_group(zarr_location(self.root / LATENTS), mode="r").attrs)

    def index(self) -> pa.Table:
        return read_parquet(self.root / INDEX).cast(INDEX_SCHEMA)

    def chunk_path(self, grid: str, name: str, row: int) -> Path:
        """The file holding one segment's latent (default zarr v3 chunk key encoding; the k = 1 layout)."""
        return self.root / LATENTS / grid / name / "c" / str(row) / "0" / "0" / "0" / "0"
