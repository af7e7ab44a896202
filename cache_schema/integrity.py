"""What keeps damage between runs visible: missing shards, changed merged tables, durable writes.

- A reader never turns a missing shard into zeros: zarr reads an absent shard file as its fill
  value, so every reader of a sharded store first calls `require_shard` (an `ArtifactError`
  naming the file and the command that rebuilds it).
- Every merged Parquet table of an artifact (the segment store's cameras, hands and index, the
  feature cache's index, a predictions table, ...) has its SHA-256, size and mtime recorded in
  `artifact.json` (`extra.tables`, keyed by its path inside the artifact) when its stage
  finishes. Each open checks size and mtime (one `stat`, `check_table`); `validate` checks the
  SHA-256 (`verify_table`). A table that changed is an error naming it and the repair command.
"""

from __future__ import annotations

from pathlib import Path

from .artifact import ArtifactError, read_meta, write_meta
from .errors import ChangedTable
from .layout import REPAIR_KEY, TABLES_KEY
from .storage import ObjectPath, locate, location, storage_for
from .tables import check_table, current_stamp, file_checksum, version_field


class MissingShard(ArtifactError):
    """A shard a completion record vouches for is not on disk."""


def require_shard(path: str | Path, what: str, repair: str) -> None:
    """Raise `MissingShard` unless the shard file `path` exists (zarr would read it as zeros)."""
    storage, key = locate(path)
    if not storage.exists(key):
        raise MissingShard(
            f"{path}: the shard of {what} is missing (a store never reads it as zeros); rebuild it: {repair}"
        )


def shard_file(array_root: str | Path, array, row: int) -> Path:
    """The file holding `row` of a zarr v3 array whose outer chunk (shard, or chunk when it is
    unsharded) spans whole rows on axis 0 and everything on the other axes (default chunk keys)."""
    per = int((array.shards or array.chunks)[0])
    return location(array_root).joinpath("c", str(int(row) // per), *["0"] * (array.ndim - 1))


def ensure_shard(shard: Path | ObjectPath, array) -> None:
    """After a whole-shard write: zarr stores no file for a shard that is all fill value (a black
    segment of frames, an all-zero latent), which `require_shard` would then take for a lost one.
    Write the empty shard zarr itself would read as fill: an index of "never written" entries
    (2**64 - 1 twice per inner chunk) and its crc32c, the sharding codec's default index layout."""
    if shard.exists():
        return
    if array.shards is None:  # unsharded: one chunk per file; write_empty_chunks cannot be avoided here
        return
    import google_crc32c  # zarr's own dependency for the crc32c codec

    inner = 1
    for outer, chunk in zip(array.shards, array.chunks):
        inner *= int(outer) // int(chunk)
    index = b"\xff" * (16 * inner)
    shard.parent.mkdir(parents=True, exist_ok=True)
    shard.write_bytes(index + int(google_crc32c.value(index)).to_bytes(4, "little"))


def repair_command(root: str | Path, default: str) -> str:
    """The command that rebuilds the artifact at `root`, as its stage recorded it (else `default`)."""
    meta = read_meta(location(root))
    return str((meta.extra.get(REPAIR_KEY) if meta else None) or default)


def remove_shard(path: str | Path) -> None:
    """Delete a shard file before it is written whole again, so a damaged (truncated, bad index)
    shard is replaced instead of being read back by zarr's read-modify-write."""
    location(path).unlink(missing_ok=True)


def fsync_path(path: str | Path, up_to: str | Path | None = None) -> None:
    """fsync a written file, then its folder and each parent up to `up_to` (new folders' entries).
    Nothing to do on an object store: a completed PUT is durable (`Storage.fsync`)."""
    storage, key = locate(path)
    storage.fsync(key, up_to)


# --------------------------------------------------------------------------- merged tables


def table_stamp(path, with_hash: bool = True) -> dict:
    """{size, mtime_ns} of a table on disk, {size, version} (its ETag) on an object store, and its
    SHA-256 with `with_hash` (see tables.check_table)."""
    now = current_stamp(path)
    if now is None:
        raise FileNotFoundError(f"{path}: not found")
    out = {"size": now[0], version_field(path): now[1]}
    if with_hash:
        out["sha256"] = file_checksum(path)
    return out


def merged_tables(root) -> list[str]:
    """The artifact's merged Parquet tables, relative to it: at its top and one folder down
    (targets/{kind}/index.parquet), never the per-item parts or the completion index."""
    store = storage_for(root)
    files, folders = store.list_dir("")  # one listing of the top, one of each folder worth a look
    found = [name for name in [*files, *folders] if name.endswith(".parquet")]
    for sub in folders:
        if not sub.startswith(".") and sub not in ("items", "done", "runs") and not sub.endswith(".zarr"):
            inner, inner_folders = store.list_dir(sub)
            found += [f"{sub}/{name}" for name in [*inner, *inner_folders] if name.endswith(".parquet")]
    return sorted(rel for rel in found if not rel.rpartition("/")[2].startswith("."))


def record_tables(root, repair: str) -> dict:
    """Record stamps (SHA-256 only where size or version changed) of the merged tables in artifact.json."""
    root = location(root)
    meta = read_meta(root)
    if meta is None:
        return {}
    field = version_field(root)
    old = dict(meta.extra.get(TABLES_KEY) or {})
    new = {}
    for rel in merged_tables(root):
        cheap = table_stamp(root / rel, with_hash=False)
        prev = old.get(rel) or {}
        if prev.get("size") == cheap["size"] and prev.get(field) == cheap[field] and prev.get("sha256"):
            new[rel] = prev
        else:
            new[rel] = dict(cheap, sha256=file_checksum(root / rel))
    if new != old or meta.extra.get(REPAIR_KEY) != repair:
        meta.extra[TABLES_KEY] = new
        meta.extra[REPAIR_KEY] = repair
        write_meta(root, meta)
    return new


def table_problems(root, full: bool) -> list[str]:
    """Every recorded merged table of the artifact that is missing or changed (SHA-256 with `full`)."""
    root = location(root)
    meta = read_meta(root)
    problems = []
    for rel, stamp in sorted(((meta.extra.get(TABLES_KEY) or {}) if meta else {}).items()):
        path = root / rel
        try:
            check_table(path)
            if full and file_checksum(path) != stamp.get("sha256"):
                problems.append(f"{rel}: its SHA-256 differs from the one recorded (bytes changed)")
        except ChangedTable as exc:
            problems.append(f"{rel}: {str(exc).split(': ', 1)[1]}")
    return problems
