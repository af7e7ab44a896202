"""The `cameras` and `hands` tables (docs/architecture.md §2.3): schemas, construction, Parquet I/O, validation.

Every other module imports column names from here; nobody spells them out by hand.
Validation errors name the file, the row (segment, frame, side) and the problem, because a
wrong number in a metrics table is worse than no number.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from vidihand.conventions import NUM_JOINTS, NUM_VERTICES, SIDES

from .errors import ChangedTable
from .layout import ARTIFACT_META, REPAIR_KEY, TABLES_KEY
from .storage import ObjectPath, locate, location, storage_for

CAMERAS_SCHEMA = pa.schema(
    [
        ("segment_id", pa.string()),
        ("dataset", pa.string()),
        ("sequence", pa.string()),
        ("start_frame", pa.int32()),
        ("num_frames", pa.int32()),
        ("fps", pa.float32()),
        ("width", pa.int32()),  # unpadded size after resize: the image bounds for metrics
        ("height", pa.int32()),
        ("fx", pa.float32()),
        ("fy", pa.float32()),
        ("cx", pa.float32()),
        ("cy", pa.float32()),
        ("split", pa.string()),
    ]
)

# name -> (flat length, nullable) for the fixed-size list columns of `hands`.
HAND_ARRAY_COLUMNS = {
    "joints3d": (NUM_JOINTS * 3, False),
    "vertices": (NUM_VERTICES * 3, True),  # null for joints-only labels (EgoDex)
    "global_orient": (9, True),
    "hand_pose": (15 * 9, True),
    "betas": (10, True),
}

HANDS_SCHEMA = pa.schema(
    [
        pa.field("segment_id", pa.string(), nullable=False),
        pa.field("frame", pa.int32(), nullable=False),
        pa.field("side", pa.string(), nullable=False),
        pa.field("score", pa.float32()),
    ]
    + [
        pa.field(name, pa.list_(pa.float32(), length), nullable=nullable)
        for name, (length, nullable) in HAND_ARRAY_COLUMNS.items()
    ]
)


# One row per segment frame whose camera pose the dataset gives (HOT3D, ARCTIC, EgoDex, synthetic):
# the camera-to-world rigid motion of the frame's (OpenCV, preprocessed) camera, X_world = R·X_cam + t.
# float64: the datasets' own poses are float64, and a world origin metres away would cost float32
# its micrometres; ~100 bytes a frame, a fifth of that frame's two hands in the `hands` table.
CAMERA_POSES_SCHEMA = pa.schema(
    [
        pa.field("segment_id", pa.string(), nullable=False),
        pa.field("frame", pa.int32(), nullable=False),
        pa.field("rotation", pa.list_(pa.float64(), 9), nullable=False),  # row-major 3×3
        pa.field("translation", pa.list_(pa.float64(), 3), nullable=False),  # metres
    ]
)
ROTATION_TOLERANCE = 1e-4  # max |RᵀR − I| and |det R − 1| of a stored rotation (float32 sources: ~1e-7)

VALIDATE_ROWS = 8192  # rows per block when scanning array columns for NaN/inf


class TableError(ValueError):
    """A `cameras` or `hands` table that does not satisfy its contract."""


# --------------------------------------------------------------------------- construction


def _fixed_list(values: Sequence[np.ndarray | None], length: int) -> pa.Array:
    """Build a fixed_size_list<float32>[length] column; None entries become nulls."""
    mask = np.array([v is None for v in values], dtype=bool)
    flat = np.zeros((len(values), length), dtype=np.float32)
    for i, v in enumerate(values):
        if v is not None:
            flat[i] = np.asarray(v, dtype=np.float32).reshape(length)
    child = pa.array(flat.reshape(-1), type=pa.float32())
    arr = pa.FixedSizeListArray.from_arrays(child, length)
    if mask.any():
        arr = pa.FixedSizeListArray.from_arrays(child, length, mask=pa.array(mask))
    return arr


def hands_table(
    segment_id: Sequence[str],
    frame: Sequence[int],
    side: Sequence[str],
    joints3d: Sequence[np.ndarray],
    score: Sequence[float] | None = None,
    vertices: Sequence[np.ndarray | None] | None = None,
    global_orient: Sequence[np.ndarray | None] | None = None,
    hand_pose: Sequence[np.ndarray | None] | None = None,
    betas: Sequence[np.ndarray | None] | None = None,
) -> pa.Table:
    """A `hands` table from per-row values (arrays of any shape with the right element count)."""
    n = len(segment_id)
    columns = {
        "segment_id": pa.array(list(segment_id), pa.string()),
        "frame": pa.array(np.asarray(frame, dtype=np.int32), pa.int32()),
        "side": pa.array(list(side), pa.string()),
        "score": pa.array(np.ones(n, np.float32) if score is None else np.asarray(score, np.float32), pa.float32()),
    }
    given = dict(
        joints3d=joints3d,
        vertices=vertices,
        global_orient=global_orient,
        hand_pose=hand_pose,
        betas=betas,
    )
    for name, (length, _) in HAND_ARRAY_COLUMNS.items():
        values = given[name] if given[name] is not None else [None] * n
        columns[name] = _fixed_list(list(values), length)
    return pa.Table.from_pydict(columns, schema=HANDS_SCHEMA)


def empty_hands_table() -> pa.Table:
    return HANDS_SCHEMA.empty_table()


def cameras_table(rows: Iterable[dict]) -> pa.Table:
    rows = list(rows)
    return pa.Table.from_pylist(rows, schema=CAMERAS_SCHEMA)


def camera_poses_table(segment_id: Sequence[str], frame: Sequence[int], camera_to_world: np.ndarray) -> pa.Table:
    """A `camera_poses` table from per-row values.

    Args:
        segment_id: [N] segment of each row.
        frame: [N] frame within the segment.
        camera_to_world: [N, 4, 4] (or [N, 3, 4]) rigid motion X_world = R·X_cam + t.
    """
    pose = np.asarray(camera_to_world, dtype=np.float64).reshape(len(segment_id), -1, 4)
    columns = {
        "segment_id": pa.array(list(segment_id), pa.string()),
        "frame": pa.array(np.asarray(frame, dtype=np.int32), pa.int32()),
        "rotation": pa.FixedSizeListArray.from_arrays(pa.array(pose[:, :3, :3].reshape(-1), pa.float64()), 9),
        "translation": pa.FixedSizeListArray.from_arrays(pa.array(pose[:, :3, 3].reshape(-1), pa.float64()), 3),
    }
    return pa.Table.from_pydict(columns, schema=CAMERA_POSES_SCHEMA)


def empty_camera_poses_table() -> pa.Table:
    return CAMERA_POSES_SCHEMA.empty_table()


def camera_pose_arrays(table: pa.Table) -> tuple[np.ndarray, np.ndarray]:
    """The rows of a `camera_poses` table as rotations [N, 3, 3] and translations [N, 3], float64."""
    n = table.num_rows
    if not n:
        return np.zeros((0, 3, 3)), np.zeros((0, 3))
    rotation = np.asarray(table.column("rotation").combine_chunks().flatten(), dtype=np.float64).reshape(n, 3, 3)
    translation = np.asarray(table.column("translation").combine_chunks().flatten(), dtype=np.float64).reshape(n, 3)
    return rotation, translation


def hand_array(table: pa.Table, name: str) -> np.ndarray:
    """A fixed-size-list column as float64 `[N, ...]` (nulls become NaN rows)."""
    length = HAND_ARRAY_COLUMNS[name][0]
    col = table.column(name).combine_chunks()
    out = np.full((len(col), length), np.nan, dtype=np.float64)
    if len(col):
        valid = np.asarray(col.is_valid())
        flat = np.asarray(col.flatten(), dtype=np.float64)
        out[valid] = flat.reshape(-1, length)
    shape = {
        "joints3d": (NUM_JOINTS, 3),
        "vertices": (NUM_VERTICES, 3),
        "global_orient": (3, 3),
        "hand_pose": (15, 3, 3),
        "betas": (10,),
    }[name]
    return out.reshape((len(col),) + shape)


# --------------------------------------------------------------------------- I/O


def write_table(table: pa.Table, path: str | os.PathLike | ObjectPath, row_group_size: int | None = None) -> None:
    """Write atomically so a reader never sees half a table, and durably (`Storage.atomic_write`:
    on disk a temporary file fsynced before its rename and the folder after it, so a completion
    record written next never vouches for a table a crash could still lose; on an object store the
    Parquet bytes built in memory, then one PUT to the final key, visible whole or not at all)."""
    storage, key = locate(path)
    with storage.atomic_write(key) as fh:
        pq.write_table(table, fh, row_group_size=row_group_size)


def read_parquet(path: str | os.PathLike | ObjectPath, **kwargs) -> pa.Table:
    """`pq.read_table` on either storage (`Storage.read_with`): in place on disk; on an object
    store one GET of the whole file, then parsed from memory (`filters` still prune row groups,
    after the download)."""
    storage, key = locate(path)
    return storage.read_with(key, lambda source: pq.read_table(source, **kwargs))


# A merged table's recorded stamp (cache_schema/integrity.py): checked here, where tables are read.
# A stamp is the size plus the storage's version: `mtime_ns` on disk, `version` (the ETag) on an
# object store. A stamp recorded on the other storage (a tree copied between a disk and a bucket)
# lacks this storage's version, so its first read is settled by the SHA-256, then re-stamped.


def version_field(path) -> str:
    """The key of a table stamp's version on the storage holding `path` (`Storage.version_field`)."""
    return locate(path)[0].version_field


def current_stamp(path) -> tuple[int, int | str] | None:
    """(size, version) of a table file now, in `version_field`'s terms; None when it is missing."""
    storage, key = locate(path)
    found = storage.stat(key)
    return None if found is None else (int(found.size), storage.version_of(found))


def _owner(path) -> tuple[Path | ObjectPath, str] | None:
    """The artifact folder holding `path` (itself or up to two levels above) and its key there."""
    path = location(path)
    for parent in list(path.parents)[:2]:
        if (parent / ARTIFACT_META).exists():
            rel = path.relative_to(parent)
            return parent, str(rel)
    return None


def _recorded(path) -> tuple[dict, str, Path | ObjectPath, str] | None:
    """(recorded stamp, repair command, artifact folder, key) of a merged table, or None."""
    owner = _owner(path)
    if owner is None:
        return None
    root, key = owner
    try:
        body = json.loads((root / ARTIFACT_META).read_text())
        extra = body.get("extra") or {}
        stamp = (extra.get(TABLES_KEY) or {}).get(key)
        repair = extra.get(REPAIR_KEY) or "rerun the stage that wrote it"
    except (OSError, ValueError, AttributeError):
        return None  # a damaged artifact.json is reported by the artifact's own checks
    return (stamp, repair, root, key) if isinstance(stamp, dict) else None


def _restamp(root, key: str, size: int, field: str, version) -> None:
    """Record a table's new version once its checksum proved the bytes unchanged (a copied run tree:
    `cp -r`, `aws s3 sync`). Best effort: a read-only tree is settled by the checksum each time."""
    try:
        body = json.loads((root / ARTIFACT_META).read_text())
        body["extra"][TABLES_KEY][key].update({"size": size, field: version})
        text = json.dumps(body, indent=1, sort_keys=True, allow_nan=False)  # as artifact.write_meta writes it
        storage_for(root).put(ARTIFACT_META, text.encode())
    except (OSError, ValueError, KeyError, TypeError):
        pass


def file_checksum(path) -> str:
    """SHA-256 of a file's bytes on either storage."""
    storage, key = locate(path)
    return storage.sha256(key)


def check_table(path) -> None:
    """Cheap check on open: a merged table whose size differs from its record, or whose version
    (mtime on disk, ETag on an object store) differs and whose SHA-256 does too, is refused (see
    `_restamp`)."""
    recorded = _recorded(path)
    if recorded is None:
        return  # not (yet) recorded: a table of a running stage, or a user's own table
    stamp, repair, root, key = recorded
    field = version_field(path)
    now = current_stamp(path)
    if now is None:
        raise ChangedTable(f"{path}: missing, though its artifact records it; rebuild it: {repair}") from None
    size, version = now
    if size == stamp.get("size") and version != stamp.get(field) and stamp.get("sha256"):
        # same size, other version: a copy (new mtimes or ETags, same bytes) or an edit; the checksum
        # settles it once, and a table proved unchanged is re-stamped, never rebuilt
        if file_checksum(path) == stamp["sha256"]:
            _restamp(root, key, size, field, version)
            return
    if size != stamp.get("size") or version != stamp.get(field):
        what = "mtime" if field == "mtime_ns" else "ETag"
        raise ChangedTable(
            f"{path}: changed since its stage wrote it ({size} bytes, recorded {stamp.get('size')}; "
            f"{what} differs: {version != stamp.get(field)}); rebuild it: {repair}"
        )


def _read(path, schema: pa.Schema, what: str, fill: tuple[str, ...] = ()) -> pa.Table:
    path = location(path)
    if not path.exists():
        raise TableError(f"{path}: {what} table not found")
    check_table(path)  # a merged table of an artifact: size and mtime as recorded
    try:
        table = read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for a damaged file
        raise TableError(f"{path}: not a readable Parquet file ({exc}); regenerate it") from exc
    for name in fill:  # absent nullable columns: all null
        if name not in table.column_names:
            table = table.append_column(schema.field(name), pa.nulls(table.num_rows, schema.field(name).type))
    return conform(table, schema, str(path), what)


def conform(table: pa.Table, schema: pa.Schema, where: str, what: str) -> pa.Table:
    """Check column names, types and list lengths against `schema`; cast compatible numerics."""
    missing = [f.name for f in schema if f.name not in table.column_names]
    if missing:
        raise TableError(f"{where}: {what} table lacks column(s) {missing}; expected {schema.names}")
    columns = []
    for f in schema:
        col = table.column(f.name)
        if col.type != f.type:
            ok = (
                (pa.types.is_integer(f.type) and pa.types.is_integer(col.type))
                or (pa.types.is_floating(f.type) and (pa.types.is_floating(col.type) or pa.types.is_integer(col.type)))
                or (pa.types.is_string(f.type) and pa.types.is_large_string(col.type))
            )
            if pa.types.is_fixed_size_list(f.type) and (
                pa.types.is_list(col.type) or pa.types.is_large_list(col.type) or pa.types.is_fixed_size_list(col.type)
            ):
                col = _as_fixed_list(col, f, where, what, table)
                ok = True
            if not ok:
                raise TableError(f"{where}: {what} column {f.name!r} has type {col.type}, expected {f.type}")
            col = col.cast(f.type)
        columns.append(col)
    return pa.Table.from_arrays(columns, schema=schema)


def _as_fixed_list(col, f: pa.Field, where: str, what: str, table: pa.Table) -> pa.ChunkedArray:
    length = f.type.list_size
    col = col.combine_chunks()
    if pa.types.is_fixed_size_list(col.type):
        if col.type.list_size != length:
            raise TableError(
                f"{where}: {what} column {f.name!r} holds lists of {col.type.list_size} values, expected {length}"
            )
        return pa.chunked_array([col.cast(f.type)])
    lengths = np.asarray(pc.list_value_length(col).fill_null(length))
    bad = np.flatnonzero(lengths != length)
    if len(bad):
        i = int(bad[0])
        raise TableError(
            f"{where}: {what} row {i}{_row_label(table, i)}: column {f.name!r} has "
            f"{lengths[i]} values, expected {length}"
        )
    # Null rows hold no values in a variable-length list; give them zeros under a null mask.
    nulls = np.asarray(col.is_null())
    flat = np.zeros((len(col), length), dtype=np.float32)
    flat[~nulls] = np.asarray(pc.list_flatten(col).cast(pa.float32())).reshape(-1, length)
    values = pa.array(flat.reshape(-1), pa.float32())
    validity = pa.array(nulls) if nulls.any() else None
    return pa.chunked_array([pa.FixedSizeListArray.from_arrays(values, length, mask=validity)])


def _row_label(table: pa.Table, i: int) -> str:
    try:
        cell = {name: table.column(name)[i].as_py() for name in ("segment_id", "frame", "side")}
        return f" (segment {cell['segment_id']}, frame {cell['frame']}, side {cell['side']})"
    except Exception:
        return ""


def read_cameras(path: str | os.PathLike) -> pa.Table:
    table = _read(path, CAMERAS_SCHEMA, "cameras")
    validate_cameras(table, str(path))
    return table


def read_camera_poses(path: str | os.PathLike, cameras: pa.Table | None = None) -> pa.Table:
    """A `camera_poses` table, validated (`validate_camera_poses`); with `cameras`, only the rows of
    the segments it lists (row groups that cannot hold them are skipped), checked against it."""
    if cameras is None:
        table = _read(path, CAMERA_POSES_SCHEMA, "camera_poses")
    else:
        path = location(path)
        if not path.exists():
            raise TableError(f"{path}: camera_poses table not found")
        check_table(path)
        ids = cameras.column("segment_id").to_pylist()
        try:
            table = read_parquet(path, filters=[("segment_id", "in", ids)]) if ids else None
        except Exception as exc:  # pyarrow raises several types for a damaged file
            raise TableError(f"{path}: not a readable Parquet file ({exc}); regenerate it") from exc
        table = CAMERA_POSES_SCHEMA.empty_table() if table is None else table
        table = conform(table, CAMERA_POSES_SCHEMA, str(path), "camera_poses")
    validate_camera_poses(table, str(path), cameras=cameras)
    return table


# A method that predicts joints only may leave these out of its table (read as nulls, joints_only_ok).
MANO_COLUMNS = tuple(name for name, (_, nullable) in HAND_ARRAY_COLUMNS.items() if nullable)


def read_hands(
    path: str | os.PathLike, cameras: pa.Table | None = None, ground_truth: bool = False, joints_only_ok: bool = False
) -> pa.Table:
    """A `hands` table, validated; `joints_only_ok`: the MANO columns (vertices, rotations, shape)
    may be absent, and read as nulls (the predictions of a method that gives joints only)."""
    table = _read(path, HANDS_SCHEMA, "hands", MANO_COLUMNS if joints_only_ok else ())
    validate_hands(table, str(path), cameras=cameras, ground_truth=ground_truth)
    return table


# --------------------------------------------------------------------------- validation


def validate_cameras(table: pa.Table, where: str = "cameras") -> None:
    ids = table.column("segment_id").to_pylist()
    if len(set(ids)) != len(ids):
        dup = next(s for s in ids if ids.count(s) > 1)
        raise TableError(f"{where}: segment {dup!r} appears more than once in the cameras table")
    for name in ("fx", "fy", "cx", "cy", "fps"):
        values = np.asarray(table.column(name).to_numpy(zero_copy_only=False), dtype=np.float64)
        bad = np.flatnonzero(~np.isfinite(values) | ((values <= 0) if name in ("fx", "fy", "fps") else False))
        if len(bad):
            raise TableError(f"{where}: segment {ids[bad[0]]!r} has invalid {name}={values[bad[0]]}")
    for name in ("width", "height", "num_frames"):
        values = np.asarray(table.column(name).to_numpy(zero_copy_only=False))
        bad = np.flatnonzero(values <= 0)
        if len(bad):
            raise TableError(f"{where}: segment {ids[bad[0]]!r} has invalid {name}={values[bad[0]]}")


def validate_hands(
    table: pa.Table, where: str = "hands", cameras: pa.Table | None = None, ground_truth: bool = False
) -> None:
    """Raise `TableError` naming the first offending row.

    Checks: known sides; finite score and joint/vertex/rotation values where present; with
    `cameras`, every segment known and every frame in range; with `ground_truth`, at most one
    row per (segment, frame, side).
    """
    n = table.num_rows
    if n == 0:
        return
    sides = np.asarray(table.column("side").to_pylist(), dtype=object)
    bad = np.flatnonzero(~np.isin(sides, SIDES))
    if len(bad):
        i = int(bad[0])
        raise TableError(f"{where}: row {i}{_row_label(table, i)}: unknown side {sides[i]!r}; use 'left' or 'right'")
    frames = np.asarray(table.column("frame").to_numpy(zero_copy_only=False))
    if table.column("frame").null_count or table.column("segment_id").null_count:
        raise TableError(f"{where}: null segment_id or frame values")
    score = np.asarray(table.column("score").to_numpy(zero_copy_only=False), dtype=np.float64)
    if ground_truth and np.isnan(score).any():
        i = int(np.flatnonzero(np.isnan(score))[0])
        raise TableError(f"{where}: row {i}{_row_label(table, i)}: NaN score in ground truth")
    if np.isinf(score).any():
        i = int(np.flatnonzero(np.isinf(score))[0])
        raise TableError(f"{where}: row {i}{_row_label(table, i)}: infinite score")
    for name in HAND_ARRAY_COLUMNS:
        # In row blocks: a full split's vertices as float64 at once would cost gigabytes.
        for start in range(0, n, VALIDATE_ROWS):
            block = table.slice(start, VALIDATE_ROWS)
            present = np.asarray(block.column(name).is_valid())
            finite = np.isfinite(hand_array(block, name).reshape(block.num_rows, -1)).all(axis=1)
            bad = np.flatnonzero(present & ~finite)
            if len(bad):
                i = start + int(bad[0])
                raise TableError(f"{where}: row {i}{_row_label(table, i)}: column {name!r} holds NaN or inf")
    segments = np.asarray(table.column("segment_id").to_pylist(), dtype=object)
    if cameras is not None:
        num_frames = dict(zip(cameras.column("segment_id").to_pylist(), cameras.column("num_frames").to_pylist()))
        known = np.array([s in num_frames for s in segments])
        if not known.all():
            i = int(np.flatnonzero(~known)[0])
            raise TableError(
                f"{where}: row {i}{_row_label(table, i)}: segment {segments[i]!r} is not in the cameras table"
            )
        limit = np.array([num_frames[s] for s in segments])
        bad = np.flatnonzero((frames < 0) | (frames >= limit))
        if len(bad):
            i = int(bad[0])
            raise TableError(
                f"{where}: row {i}{_row_label(table, i)}: frame {frames[i]} is outside 0…{limit[i] - 1} of its segment"
            )
    if ground_truth:
        keys = np.array([f"{s}\x00{f}\x00{d}" for s, f, d in zip(segments, frames, sides)], dtype=object)
        uniq, first, counts = np.unique(keys, return_index=True, return_counts=True)
        if (counts > 1).any():
            k = uniq[counts > 1][0]
            rows = np.flatnonzero(keys == k)
            raise TableError(
                f"{where}: rows {rows.tolist()}{_row_label(table, int(rows[0]))}: duplicate ground-truth "
                "rows for one (segment, frame, side); keep one"
            )


def validate_camera_poses(table: pa.Table, where: str = "camera_poses", cameras: pa.Table | None = None) -> None:
    """Raise `TableError` naming the first offending row: a non-finite value, a rotation that is not
    one (|RᵀR − I| or |det R − 1| above ROTATION_TOLERANCE), two rows for one (segment, frame), and
    with `cameras` a segment it does not list or a frame outside its segment."""
    n = table.num_rows
    if n == 0:
        return
    segments = np.asarray(table.column("segment_id").to_pylist(), dtype=object)
    frames = np.asarray(table.column("frame").to_numpy(zero_copy_only=False), dtype=np.int64)

    def label(i: int) -> str:
        return f"{where}: row {i} (segment {segments[i]}, frame {frames[i]})"

    rotation, translation = camera_pose_arrays(table)
    finite = np.isfinite(rotation).all(axis=(1, 2)) & np.isfinite(translation).all(axis=1)
    if not finite.all():
        raise TableError(f"{label(int(np.flatnonzero(~finite)[0]))}: the pose holds NaN or inf")
    gram = np.abs(np.einsum("nji,njk->nik", rotation, rotation) - np.eye(3)).max(axis=(1, 2))
    det = np.abs(np.linalg.det(rotation) - 1.0)
    bad = np.flatnonzero((gram > ROTATION_TOLERANCE) | (det > ROTATION_TOLERANCE))
    if len(bad):
        i = int(bad[0])
        raise TableError(
            f"{label(i)}: 'rotation' is not a rotation (|RᵀR − I| = {gram[i]:.2g}, |det R − 1| = {det[i]:.2g})"
        )
    if cameras is not None:
        num_frames = dict(zip(cameras.column("segment_id").to_pylist(), cameras.column("num_frames").to_pylist()))
        known = np.array([s in num_frames for s in segments])
        if not known.all():
            i = int(np.flatnonzero(~known)[0])
            raise TableError(f"{label(i)}: segment {segments[i]!r} is not in the cameras table")
        limit = np.array([num_frames[s] for s in segments])
        bad = np.flatnonzero((frames < 0) | (frames >= limit))
        if len(bad):
            i = int(bad[0])
            raise TableError(f"{label(i)}: frame {frames[i]} is outside 0…{limit[i] - 1} of its segment")
    keys = np.array([f"{s}\x00{f}" for s, f in zip(segments, frames)], dtype=object)
    uniq, counts = np.unique(keys, return_counts=True)
    if (counts > 1).any():
        rows = np.flatnonzero(keys == uniq[counts > 1][0])
        raise TableError(f"{label(int(rows[0]))}: rows {rows.tolist()} give one (segment, frame) two poses; keep one")
