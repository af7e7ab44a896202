"""The segment store (docs/architecture.md §2): decoded, preprocessed frames cut into segments.

```
segments/
  artifact.json           schema, provenance, `extra.grids` {grid: {rows, T, H, W}}, codec, and
                          the merged tables' SHA-256/size/mtime (cache_schema/integrity.py)
  frames.zarr/{grid}      uint8 [N, T, H_pad, W_pad, 3]; chunk = one frame, shard = k segments
                          (`decode.shard_segments`); codec lossless (zstd) or one JPEG / JPEG XL
                          image per frame (codecs.py)
  items/<item>/           per work item: cameras.parquet, hands.parquet, index.parquet,
                          camera_poses.parquet (absent in stores decoded before it existed)
  cameras.parquet         merged over complete items (docs/architecture.md §2.3)
  hands.parquet           ground truth, merged (may be empty)
  camera_poses.parquet    camera-to-world pose per segment frame, merged (no rows for a dataset
                          without poses; absent in stores decoded before it existed)
  index.parquet           segment_id -> (grid, row)
  done/                   completion records and their index (records.py)
```

A grid is named `{T}x{H_pad}x{W_pad}`. Rows are assigned at planning time, aligned to shards,
so every work item owns whole shard files and no two workers ever write the same object. A
shard is always written whole (a damaged one is removed first) and always stored, even when
it is all fill value; a reader refuses a missing one instead of returning zeros. The overlay
targets (`targets/{skeleton|mesh}`) use this same layout.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pyarrow as pa
import zarr

from cache_schema.layout import SEGMENTS

from . import codecs, integrity, tables
from .artifact import ArtifactError
from .storage import location, on_object_store, zarr_location
from .tables import read_parquet

SCHEMA = SEGMENTS.name  # the artifact schema is cache_schema/layout.py's
VERSION = SEGMENTS.version
FRAMES = "frames.zarr"
ITEMS_DIR = "items"
CAMERAS = "cameras.parquet"
HANDS = "hands.parquet"
INDEX = "index.parquet"
CAMERA_POSES = "camera_poses.parquet"

HANDS_ROW_GROUP = 2048

INDEX_SCHEMA = pa.schema([("segment_id", pa.string()), ("grid", pa.string()), ("row", pa.int64())])


def grid_name(num_frames: int, height: int, width: int) -> str:
    return f"{num_frames}x{height}x{width}"


def parse_grid(name: str) -> tuple[int, int, int]:
    t, h, w = (int(v) for v in name.split("x"))
    return t, h, w


def segment_id(dataset: str, sequence: str, start_frame: int) -> str:
    return f"{dataset}/{sequence}/{start_frame:06d}"


def frames_checksum(frames: np.ndarray) -> str:
    """SHA-256 over shape and bytes: what a completion record promises was written."""
    h = hashlib.sha256(str(frames.shape).encode())
    h.update(np.ascontiguousarray(frames).data)
    return h.hexdigest()


class SegmentStore:
    """Read/write access to one segment-store folder (frames, overlay targets share it)."""

    def __init__(self, root):
        """`root`: a folder, or an object-store location (cache_schema/storage `location`)."""
        self.root = location(root)

    # ----------------------------------------------------------------- creation (driver only)

    def create_arrays(self, grids: dict[str, int], codec: dict | None = None, shard_segments: int = 1) -> None:
        """Create (or reopen) one array per grid with `rows` segments, stored with `codec`
        (cache_schema/codecs.py; lossless when None), `shard_segments` segments per shard file;
        idempotent."""
        spec = codecs.normalize(codec)
        group = zarr.open_group(zarr_location(self.root / FRAMES), mode="a")
        for name, rows in grids.items():
            t, h, w = parse_grid(name)
            shape = (rows, t, h, w, 3)
            if name in group:
                if tuple(group[name].shape) != shape:
                    raise ArtifactError(
                        f"{self.root / FRAMES}/{name}: has shape {group[name].shape}, the plan needs {shape}; "
                        "rerun with force=true to rebuild"
                    )
                have = shard_rows(group[name])
                if have != shard_segments:
                    raise ArtifactError(
                        f"{self.root / FRAMES}/{name}: holds {have} segment(s) per shard, the config asks for "
                        f"{shard_segments} (decode.shard_segments); rebuild it with the same command and force=true"
                    )
                stored = array_codec(group[name])
                if stored != spec:
                    raise ArtifactError(
                        f"{self.root / FRAMES}/{name}: is stored with codec {stored}, the config asks for {spec}; "
                        "rerun with force=true to rebuild"
                    )
                continue
            group.create_array(
                name,
                shape=shape,
                dtype="uint8",
                chunks=(1, 1, h, w, 3),
                shards=(shard_segments, t, h, w, 3),
                fill_value=0,
                **codecs.array_codecs(spec),
            )

    # ----------------------------------------------------------------- worker writes

    def write_segment(self, grid: str, row: int, frames: np.ndarray) -> str:
        """Write one segment's frames `[T, H, W, 3]` uint8 into its shard; returns the checksum of
        what a reader gets back (with a lossy codec: the decoded frames, read back once)."""
        array = zarr.open_array(zarr_location(self.root / FRAMES / grid), mode="r+")
        expected = tuple(array.shape[1:])
        if frames.shape != expected or frames.dtype != np.uint8:
            raise ValueError(
                f"segment for grid {grid} has shape {frames.shape} {frames.dtype}, expected {expected} uint8"
            )
        shard = integrity.shard_file(self.root / FRAMES / grid, array, row)
        integrity.remove_shard(shard)  # written whole: a damaged shard is replaced, never patched
        with zarr.config.set({"array.write_empty_chunks": True}):  # read when an array is opened
            zarr.open_array(zarr_location(self.root / FRAMES / grid), mode="r+")[row] = frames
        integrity.ensure_shard(shard, array)
        integrity.fsync_path(shard, up_to=self.root / FRAMES / grid)
        if not codecs.is_lossless(array_codec(array)):
            frames = np.asarray(array[row])
        return frames_checksum(frames)

    def write_segments(self, grid: str, segments: dict[int, np.ndarray]) -> list[str]:
        """Write several segments `{row: [T, H, W, 3]}` of one item in one zarr write (rows
        inside one shard: the shard file is written once); returns their checksums in row order,
        of what a reader gets back."""
        array = zarr.open_array(zarr_location(self.root / FRAMES / grid), mode="r+")
        rows = sorted(segments)
        if not rows:
            return []
        first, last = rows[0], rows[-1] + 1
        block = np.zeros((last - first, *array.shape[1:]), dtype=np.uint8)  # holes stay fill: not stored
        for row in rows:
            if segments[row].shape != tuple(array.shape[1:]) or segments[row].dtype != np.uint8:
                raise ValueError(
                    f"segment for grid {grid} has shape {segments[row].shape} {segments[row].dtype}, "
                    f"expected {tuple(array.shape[1:])} uint8"
                )
            block[row - first] = segments[row]
        # The item owns whole shards (rows aligned at plan time): each is removed, written whole, fsynced.
        shards = sorted({integrity.shard_file(self.root / FRAMES / grid, array, row) for row in rows})
        for shard in shards:
            integrity.remove_shard(shard)
        with zarr.config.set({"array.write_empty_chunks": True}):  # read when an array is opened
            zarr.open_array(zarr_location(self.root / FRAMES / grid), mode="r+")[first:last] = block
        for shard in shards:
            integrity.ensure_shard(shard, array)
            integrity.fsync_path(shard, up_to=self.root / FRAMES / grid)
        if not codecs.is_lossless(array_codec(array)):
            block = np.asarray(array[first:last])
        return [frames_checksum(block[row - first]) for row in rows]

    def stamps(
        self, grid: str, rows: list[int], item_file_stem: str | None = None, artifact_root: Path | None = None
    ) -> list[list]:
        """Size/mtime stamps (cache_schema/records.py) of the shard files holding `rows` and of an
        item's table files: what a completion record lists so that resume and `status` check an
        item with a few `stat`s instead of reading its pixels back. Paths are relative to
        `artifact_root` (default: this store's folder; a target kind's store sits inside one)."""
        from .records import stamp

        array = zarr.open_array(zarr_location(self.root / FRAMES / grid), mode="r")
        files = sorted({integrity.shard_file(self.root / FRAMES / grid, array, row) for row in rows})
        if item_file_stem is not None:
            folder = self.item_dir(item_file_stem)
            files += [folder / CAMERAS, folder / HANDS, folder / INDEX, folder / CAMERA_POSES]
        return [stamp(artifact_root or self.root, path) for path in files if path.exists()]

    def item_dir(self, item_file_stem: str) -> Path:
        return self.root / ITEMS_DIR / item_file_stem

    def write_item_tables(
        self, item_file_stem: str, cameras: pa.Table, hands: pa.Table, index: pa.Table, poses: pa.Table | None = None
    ) -> str:
        """Write an item's table rows; returns a checksum of their content. `poses` (a `camera_poses`
        table, empty for a dataset without poses) is written and checksummed when given; `decode`
        always gives it, so only stores decoded before it existed lack the part."""
        folder = self.item_dir(item_file_stem)
        tables.write_table(cameras, folder / CAMERAS)
        tables.write_table(hands, folder / HANDS)
        tables.write_table(index, folder / INDEX)
        if poses is None:
            return table_checksum(cameras, hands, index)
        tables.write_table(poses, folder / CAMERA_POSES)
        return table_checksum(cameras, hands, index, poses)

    # ----------------------------------------------------------------- reads

    def read_segment(self, grid: str, row: int) -> np.ndarray:
        """One segment `[T, H, W, 3]` uint8; a missing shard is an error, never zeros."""
        array = zarr.open_array(zarr_location(self.root / FRAMES / grid), mode="r")
        integrity.require_shard(
            integrity.shard_file(self.root / FRAMES / grid, array, row),
            f"row {row} of {self.root.name}/{FRAMES}/{grid}",
            integrity.repair_command(self.root, "rerun the stage that wrote it (decode, or render for targets)"),
        )
        return np.asarray(array[row])

    def read_item_tables(self, item_file_stem: str) -> tuple[pa.Table, pa.Table, pa.Table]:
        folder = self.item_dir(item_file_stem)
        return (
            read_parquet(folder / CAMERAS).cast(tables.CAMERAS_SCHEMA),
            read_parquet(folder / HANDS).cast(tables.HANDS_SCHEMA),
            read_parquet(folder / INDEX).cast(INDEX_SCHEMA),
        )

    def read_item_poses(self, item_file_stem: str) -> pa.Table | None:
        """An item's `camera_poses` part, or None for an item decoded before the part existed."""
        path = self.item_dir(item_file_stem) / CAMERA_POSES
        return read_parquet(path).cast(tables.CAMERA_POSES_SCHEMA) if path.exists() else None

    def item_checksum(self, item_file_stem: str) -> str:
        """`write_item_tables`'s checksum recomputed from the item's parts on disk."""
        poses = self.read_item_poses(item_file_stem)
        return table_checksum(*self.read_item_tables(item_file_stem), *([] if poses is None else [poses]))

    def finalize(self, item_file_stems: list[str]) -> None:
        """Merge the per-item tables of the given (complete) items into the store's tables."""
        cams, hands, index = (
            [self._read_parts(item_file_stems, name, schema)]
            for name, schema in ((CAMERAS, tables.CAMERAS_SCHEMA), (HANDS, tables.HANDS_SCHEMA), (INDEX, INDEX_SCHEMA))
        )
        merged_cams = pa.concat_tables(cams).sort_by("segment_id")
        tables.write_table(merged_cams, self.root / CAMERAS)
        # Small row groups, sorted by segment: a reader of one segment's hands (`hands_for`)
        # touches only the row groups whose statistics can hold it.
        merged_hands = pa.concat_tables(hands).sort_by(
            [("segment_id", "ascending"), ("frame", "ascending"), ("side", "ascending")]
        )
        tables.write_table(merged_hands, self.root / HANDS, row_group_size=HANDS_ROW_GROUP)
        tables.write_table(pa.concat_tables(index).sort_by("segment_id"), self.root / INDEX)
        # Parts of items decoded before camera poses were kept are absent: their segments have no
        # rows, and a store none of whose items has a part has no merged table (readers: None).
        poses = self._read_optional_parts(item_file_stems, CAMERA_POSES, tables.CAMERA_POSES_SCHEMA)
        if poses is not None:
            merged = poses.sort_by([("segment_id", "ascending"), ("frame", "ascending")])
            tables.write_table(merged, self.root / CAMERA_POSES, row_group_size=HANDS_ROW_GROUP)

    def _read_parts(self, stems: list[str], name: str, schema: pa.Schema) -> pa.Table:
        """One table over every item's part, read as one multi-threaded dataset scan: at 1 M
        segments the parts are tens of thousands of small files, and opening them one by one
        dominates the merge (benchmarks/scale.py). Parts whose schema differs (an older store)
        are read and cast one by one."""
        import pyarrow.dataset as pads

        if not stems:
            return schema.empty_table()
        if on_object_store(self.root):  # one GET per part (a dataset scan would need pyarrow's S3 client)
            return pa.concat_tables([read_parquet(self.item_dir(stem) / name).cast(schema) for stem in stems])
        files = [str(self.item_dir(stem) / name) for stem in stems]
        try:
            return pads.dataset(files, schema=schema, format="parquet").to_table(use_threads=True)
        except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError):
            return pa.concat_tables([read_parquet(f).cast(schema) for f in files])

    def _read_optional_parts(self, stems: list[str], name: str, schema: pa.Schema) -> pa.Table | None:
        """`_read_parts` of a part some items may lack (None when none has it): one scan when all
        have it, the present ones otherwise (one `stat` each, only then)."""
        if not stems:
            return None
        try:
            return self._read_parts(stems, name, schema)
        except (FileNotFoundError, OSError, pa.ArrowInvalid):
            present = [stem for stem in stems if (self.item_dir(stem) / name).exists()]
            return self._read_parts(present, name, schema) if present else None

    def cameras(self) -> pa.Table:
        return tables.read_cameras(self.root / CAMERAS)

    def has_camera_poses(self) -> bool:
        """Whether the store keeps camera poses (stores decoded before they existed do not)."""
        return (self.root / CAMERA_POSES).exists()

    def camera_poses(self, cameras: pa.Table | None = None) -> pa.Table | None:
        """The merged `camera_poses` table, validated (against `cameras` when given), or None for a
        store decoded before camera poses were kept (docs/architecture.md §2.3)."""
        if not self.has_camera_poses():
            return None
        return tables.read_camera_poses(self.root / CAMERA_POSES, cameras=cameras)

    def camera(self, segment_id: str) -> dict:
        """One segment's `cameras` row, reading only the row groups that can hold it."""
        integrity.check_table(self.root / CAMERAS)
        table = read_parquet(self.root / CAMERAS, filters=[("segment_id", "=", segment_id)])
        rows = tables.conform(table, tables.CAMERAS_SCHEMA, str(self.root / CAMERAS), "cameras").to_pylist()
        if not rows:
            raise KeyError(f"{self.root / CAMERAS}: no camera row for segment {segment_id!r}")
        return rows[0]

    def hands(self) -> pa.Table:
        return tables.read_hands(self.root / HANDS, ground_truth=True)

    def hands_for(self, segment_id: str) -> pa.Table:
        """The ground-truth rows of one segment, reading only the row groups that can hold it."""
        integrity.check_table(self.root / HANDS)
        table = read_parquet(self.root / HANDS, filters=[("segment_id", "=", segment_id)])
        return tables.conform(table, tables.HANDS_SCHEMA, str(self.root / HANDS), "hands")

    def index_table(self) -> pa.Table:
        integrity.check_table(self.root / INDEX)
        return read_parquet(self.root / INDEX).cast(INDEX_SCHEMA)

    def index(self) -> dict[str, tuple[str, int]]:
        integrity.check_table(self.root / INDEX)
        table = read_parquet(self.root / INDEX)
        return {
            s: (g, int(r)) for s, g, r in zip(*(table.column(c).to_pylist() for c in ("segment_id", "grid", "row")))
        }


def overlay_hands(hands: pa.Table) -> list[tuple[int, str, np.ndarray, np.ndarray | None]]:
    """A segment's `hands` rows as `vidihand.hands.render.overlay_targets` takes them:
    [(frame, side, joints [21, 3], vertices [778, 3] or None)]."""
    if not hands.num_rows:
        return []
    joints = tables.hand_array(hands, "joints3d")
    vertices = tables.hand_array(hands, "vertices")
    valid = np.asarray(hands.column("vertices").is_valid())
    frames = hands.column("frame").to_pylist()
    sides = hands.column("side").to_pylist()
    return [(frames[i], sides[i], joints[i], vertices[i] if valid[i] else None) for i in range(hands.num_rows)]


def array_codec(array: zarr.Array) -> dict:
    """The codec setting (cache_schema/codecs.py) a frame array was created with."""
    for codec in _inner_codecs(array):
        if isinstance(codec, codecs.ImageCodec):
            config = codec.to_dict()["configuration"]
            return codecs.normalize({"name": config.pop("format"), **config})
    return codecs.normalize(codecs.LOSSLESS)


def shard_rows(array: zarr.Array) -> int:
    """Segments per shard file of a frame array (1 in stores made before shards were batched)."""
    shards = getattr(array, "shards", None)
    return int(shards[0]) if shards else 1


def _inner_codecs(array: zarr.Array) -> list:
    out = []
    for codec in getattr(array.metadata, "codecs", ()):
        out.append(codec)
        out.extend(getattr(codec, "codecs", ()))  # the sharding codec's inner pipeline
    return out


def table_checksum(*parts: pa.Table) -> str:
    """SHA-256 of the tables' Arrow IPC bytes (chunking normalised, so a Parquet round trip
    of the same rows gives the same checksum)."""
    h = hashlib.sha256()
    for table in parts:
        sink = pa.BufferOutputStream()
        with pa.ipc.new_stream(sink, table.schema) as writer:
            writer.write_table(table.combine_chunks())
        h.update(sink.getvalue().to_pybytes())
    return h.hexdigest()
