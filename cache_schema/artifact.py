"""What every artifact folder has in common (docs/architecture.md §2–3).

```
<artifact>/
  artifact.json        schema name + version, provenance hash and the values it was made from
  done/                completion records, one per work payload (cache_schema/records.py), written
                       last, atomically, and the completion index
  failures.json        the last run's deterministic failures (item, error)
  runs/<stamp>.json    one run record per run: per-item manifests (node, pid, seconds); the stamp
                       (UTC microseconds, host, pid, random) never collides across hosts
  .lock                held by the one run that may write (host, pid, start time, heartbeat)
  .lock.guard          flock'ed while a run takes, judges or releases .lock (never deleted)
```

A completion record carries the checksum of what its item wrote plus a checksum of the record
itself, so a torn or hand-edited record is never trusted.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import socket
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cache_schema import records
from cache_schema.errors import ArtifactError, stable_hash
from cache_schema.layout import ARTIFACT_META, KNOWN_SCHEMAS
from cache_schema.storage import (
    CLEAR_TRASH_PREFIX,
    LOCK_FILE,
    LeaseHeld,
    LeaseLost,
    MissingObject,
    file_sha256,  # noqa: F401 (re-exported for the stages)
    location,
    storage_for,
    write_text,
)

log = logging.getLogger(__name__)

DONE_DIR = records.DONE_DIR
FAILURES_FILE = "failures.json"
RUNS_DIR = "runs"


class ProvenanceMismatch(ArtifactError):
    pass


class LockHeld(ArtifactError):
    pass


class LockLost(ArtifactError):
    """This run's lock or lease was taken over: it stops writing."""


class DamagedMeta(ArtifactError):
    """An artifact.json that cannot be read; `force=true` rebuilds the artifact."""


atomic_write_text = write_text  # the one durable small-file write (`storage.write_text`), for the stages


item_filename = records.item_filename  # a work item id as one flat, reversible file name


# --------------------------------------------------------------------------- completion records
#
# The record files and the completion index live in cache_schema/records.py; these are the
# per-item forms the stages and the loader call.


def write_done(root: Path, item_id: str, checksum: str, info: dict | None = None, files: list | None = None) -> None:
    """Write the completion record of one item. Call only after all its data is on disk."""
    records.write_record(root, [records.entry(item_id, checksum, info, files)])


def write_done_many(root: Path, entries: list[dict]) -> Path:
    """One completion record for several items (`records.entry` dicts), after all their data."""
    return records.write_record(root, entries)


# One index per artifact root, reloaded when `done/` changes (its mtime), so a driver that asks
# for many items' records one by one (a loader's catalog, a plan) reads the records once.
_INDEXES: dict[str, tuple[int, records.CompletionIndex]] = {}


def completion_index(root: Path) -> records.CompletionIndex:
    """The artifact's completion index (reconciled with `done/`), cached while `done/` is unchanged
    (`Storage.folder_version`: its mtime on disk). Where a folder has no version (an object
    store) each call reconciles: one listing and the new records."""
    store = storage_for(root)
    key = store.identity()
    before = store.folder_version(DONE_DIR)
    cached = _INDEXES.get(key)
    if before is not None and cached is not None and cached[0] == before:
        return cached[1]
    index = records.CompletionIndex.load(root)
    after = store.folder_version(DONE_DIR)
    # A folder changed less than a second ago may change again within its mtime's granularity:
    # trust the cache only for a folder that had been quiet.
    if after is not None and time.time_ns() - after > 1_000_000_000:
        _INDEXES[key] = (after, index)
    else:
        _INDEXES.pop(key, None)
    return index


def forget_index(root: Path) -> None:
    _INDEXES.pop(storage_for(root).identity(), None)


def read_done(root: Path, item_id: str) -> dict | None:
    """The completion record of an item ({item, checksum, info, files}), or None if absent, torn or
    tampered with."""
    index = completion_index(root)
    row = index.find(item_id)
    return index.record(row) if row >= 0 else None


def remove_done(root: Path, item_id: str) -> None:
    remove_done_many(root, [item_id])


def remove_done_many(root: Path, item_ids: list[str]) -> None:
    """Drop these items' records (a batch record keeps its other items). Driver only, under the lock."""
    records.remove_items(root, item_ids, completion_index(root))
    forget_index(root)


def restamp_done(root: Path, settled: list[dict]) -> None:
    """Re-stamp the records of items proven unchanged by their checksums (`records.restamp_items`)."""
    records.restamp_items(root, settled)
    forget_index(root)


def list_done(root: Path) -> list[str]:
    return completion_index(root).table.column("item").to_pylist()


# --------------------------------------------------------------------------- meta and provenance


@dataclass
class ArtifactMeta:
    schema: str
    version: int
    provenance: str  # stable_hash(provenance_inputs)
    provenance_inputs: dict
    extra: dict


def read_meta(root: Path) -> ArtifactMeta | None:
    store = storage_for(root)
    path = store.describe(ARTIFACT_META)
    try:
        raw = store.read(ARTIFACT_META)
    except MissingObject:
        return None
    except OSError as exc:  # a folder in its place, no permission
        raise DamagedMeta(
            f"{path}: unreadable artifact metadata ({type(exc).__name__}: {exc}); rerun with force=true to rebuild"
        ) from None
    try:
        body = json.loads(raw)
        if not isinstance(body, dict):
            raise ValueError(f"holds a JSON {type(body).__name__}, not an object")
        meta = ArtifactMeta(
            body["schema"],
            int(body["version"]),
            body["provenance"],
            body.get("provenance_inputs", {}),
            body.get("extra", {}),
        )
        if not all(isinstance(v, t) for v, t in ((meta.schema, str), (meta.provenance, str))):
            raise ValueError("schema and provenance must be strings")
        if not isinstance(meta.provenance_inputs, dict) or not isinstance(meta.extra, dict):
            raise ValueError("provenance_inputs and extra must be objects")
        return meta
    except (OSError, KeyError, TypeError, ValueError) as exc:  # ValueError: bad JSON or UTF-8 too
        raise DamagedMeta(
            f"{path}: unreadable artifact metadata ({type(exc).__name__}: {exc}); rerun with force=true to rebuild"
        ) from None


def write_meta(root: Path, meta: ArtifactMeta) -> None:
    body = {
        "schema": meta.schema,
        "version": meta.version,
        "provenance": meta.provenance,
        "provenance_inputs": meta.provenance_inputs,
        "extra": meta.extra,
    }
    try:
        text = json.dumps(body, indent=1, sort_keys=True, allow_nan=False)
    except (TypeError, ValueError) as exc:  # a table, an array, a NaN: nothing a reader could trust
        raise ArtifactError(
            f"{storage_for(root).describe(ARTIFACT_META)}: refusing to record a value that is not plain JSON "
            f"({exc}); keep in-memory data in Plan.data, not Plan.meta"
        ) from None
    storage_for(root).put(ARTIFACT_META, text.encode())  # on disk: a temporary file fsynced, renamed in


def open_or_create(
    root: Path,
    schema: str,
    version: int,
    provenance_inputs: dict,
    extra: dict | None = None,
    force: bool = False,
) -> tuple[ArtifactMeta, bool]:
    """Open the artifact at `root` for writing, creating it when absent. Call with the lock held.

    Returns (meta, created). A folder made for another provenance or schema is refused with
    an error naming both hashes; `force=True` deletes it (`clear_artifact`) and starts again,
    but only when its `artifact.json` names a schema this project writes. A folder without
    `artifact.json` that holds anything else than what this module leaves there is not ours:
    it is refused, never adopted (and so never deleted later).
    """
    root = location(root)
    storage_for(root).finish_clear(_is_lock_file, ARTIFACT_META)  # a clear that was interrupted
    wanted = ArtifactMeta(schema, version, stable_hash(provenance_inputs), provenance_inputs, extra or {})
    try:
        existing = read_meta(root)
    except DamagedMeta:
        if not force or not _looks_like_an_artifact(root):
            raise
        log.warning("force=true: %s has a damaged %s; deleting it to rebuild", root, ARTIFACT_META)
        clear_artifact(root)
        existing = None
    if existing is None:
        _refuse_foreign(root)
    elif not force:
        if existing.schema != schema or existing.version != version:
            raise ArtifactError(
                f"{root}: holds a {existing.schema} v{existing.version} artifact, this code writes "
                f"{schema} v{version}; move it away or rerun with force=true to rebuild"
            )
        if existing.provenance != wanted.provenance:
            diff = describe_difference(existing.provenance_inputs, provenance_inputs)
            raise ProvenanceMismatch(
                f"{root}: was built with provenance {existing.provenance[:16]} but the current "
                f"config expects {wanted.provenance[:16]} ({diff}). Use another paths.root, or "
                "rerun with force=true to rebuild it."
            )
        return existing, False
    else:
        if existing.schema not in {s.name for s in KNOWN_SCHEMAS} | {schema}:
            raise ArtifactError(
                f"{root}: its {ARTIFACT_META} names schema {existing.schema!r}, which this project does not "
                "write; force=true deletes only this project's artifacts. Move the folder away or choose "
                "another paths.root."
            )
        log.warning("force=true: deleting %s (provenance %s) to rebuild it", root, existing.provenance[:16])
        clear_artifact(root)
    root.mkdir(parents=True, exist_ok=True)  # nothing to create on an object store
    write_meta(root, wanted)
    return wanted, True


# Names an artifact folder may hold before its artifact.json exists: the lock, and what an
# interrupted `write_meta` or `clear_artifact` left.
_TRASH_PREFIX = CLEAR_TRASH_PREFIX  # what `Storage.clear` moves the files into on disk


def _ours_without_meta(name: str) -> bool:
    return _is_lock_file(name) or name.startswith(f".{ARTIFACT_META}.tmp") or name.startswith(_TRASH_PREFIX)


def _is_lock_file(name: str) -> bool:
    """The lock, its guard and a lock being written: never moved or deleted by `clear_artifact`."""
    return name in (LOCK_FILE, f"{LOCK_FILE}.guard") or name.startswith(f".{LOCK_FILE}.tmp")


def _looks_like_an_artifact(root: Path) -> bool:
    """A folder with a (damaged) artifact.json and the records only this module writes."""
    root = location(root)
    return any((root / name).exists() for name in (DONE_DIR, RUNS_DIR, FINALIZED_FILE, FAILURES_FILE))


def _refuse_foreign(root) -> None:
    """Refuse a folder (or an object-store prefix) without `artifact.json` that holds anything else
    than what this module leaves there: it is not ours, so it is never adopted (and so never
    deleted later). One listing of its top level on either storage (`Storage.list_dir`: one scandir,
    or one delimited LIST request, never a walk of what may be a large foreign tree)."""
    store = storage_for(root)
    if store.root_is_file():
        raise ArtifactError(f"{root}: exists and is not a folder; move it away or choose another paths.root")
    files, folders = store.list_dir("")
    foreign = sorted(name for name in [*files, *folders] if not _ours_without_meta(name))
    if foreign:
        shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
        what = store.entries
        raise ArtifactError(
            f"{root}: exists, holds {what} ({shown}) and no {ARTIFACT_META}, so it is not an artifact of this "
            "project; it is left alone. Move it away or choose another paths.root."
        )


def clear_artifact(root: Path) -> None:
    """Delete everything in the artifact folder except the lock we hold; call with the lock held.

    The delete cannot be left half done (`Storage.clear`): on disk `artifact.json` moves first,
    in one rename, into a trash folder inside the artifact, which from then on is no artifact at
    all, and a delete interrupted at any point is finished by the next `open_or_create`; on an
    object store (no rename) the completion records go first, so an interrupted clear leaves an
    artifact whose items are simply not done, and `artifact.json` last.
    """
    storage_for(root).clear(_is_lock_file, commit=ARTIFACT_META, first=DONE_DIR)


def describe_difference(old: dict, new: dict, prefix: str = "") -> str:
    """Name the first few keys whose values differ between two provenance dicts."""
    diffs = []
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key), new.get(key)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            diffs.append(describe_difference(a, b, f"{prefix}{key}."))
        else:
            diffs.append(f"{prefix}{key}: {_short(a)} -> {_short(b)}")
    return "; ".join(d for d in diffs if d)[:600] or "no visible difference"


def _short(value: Any) -> str:
    text = json.dumps(value, default=str) if not isinstance(value, str) else value
    return text if len(text) <= 60 else text[:57] + "..."


# --------------------------------------------------------------------------- failures and run records


def write_failures(root: Path, failures: Iterable[dict]) -> Path | str:
    store = storage_for(root)
    store.put(FAILURES_FILE, json.dumps(list(failures), indent=1).encode())
    return store.where(FAILURES_FILE)


def read_failures(root: Path) -> list[dict]:
    try:
        return json.loads(storage_for(root).read(FAILURES_FILE))
    except MissingObject:
        return []


def write_run_record(root: Path, record: dict) -> Path:
    """`runs/<UTC stamp to the microsecond>-<host>-<pid>-<random>.json`: names sort by time, and two
    runs on two hosts (or two in one second on one host) never share a name."""
    now = time.time()
    host = "".join(c if c.isalnum() or c in "-_." else "_" for c in socket.gethostname())[:64] or "host"
    stamp = (
        time.strftime("%Y%m%d-%H%M%S", time.gmtime(now))
        + f".{int(now % 1 * 1e6):06d}-{host}-{os.getpid()}-{secrets.token_hex(4)}"
    )
    store = storage_for(root)
    key = f"{RUNS_DIR}/{stamp}.json"
    store.create(key, json.dumps(record, indent=1, default=str).encode())  # the name never collides
    return store.where(key)


def read_run_records(root: Path) -> list[dict]:
    store = storage_for(root)
    keys = sorted(k for k in store.list(RUNS_DIR) if k.endswith(".json") and "/." not in k)
    return [json.loads(store.read(k)) for k in keys]


# --------------------------------------------------------------------------- the writer lock


class ArtifactLock:
    """One writer per artifact: the storage's writer lock of its root (`Storage.lock`), whatever
    holds it — a `.lock` file decided under `flock` on disk (storage/local.py `FileLock`), a lease
    kept by create-if-absent and compare-and-swap on an object store (storage/lease.py). A holder
    is stale once its heartbeat (every `heartbeat_s`) is older than `stale_after_s`, which must be
    at least three heartbeats (on disk a holder on this host only once its process is gone).
    """

    def __init__(self, root: Path, heartbeat_s: float = 10.0, stale_after_s: float = 120.0):
        if stale_after_s < 3 * heartbeat_s:
            raise ArtifactError(
                f"lock_stale_after_s={stale_after_s:g} is below three heartbeats ({3 * heartbeat_s:g} s): a live "
                f"writer on another host would lose its lock; use lock_stale_after_s={3 * heartbeat_s:g} or more"
            )
        self._lock = storage_for(root).lock("", heartbeat_s, stale_after_s)
        self.path = self._lock.path

    def acquire(self) -> ArtifactLock:
        try:
            self._lock.acquire()
        except LeaseHeld as exc:
            raise LockHeld(str(exc)) from None
        return self

    def holder(self) -> dict | None:
        """The lock's holder as recorded (host, pid, started, token), None when there is none."""
        return self._lock.holder()

    def renew(self) -> bool:
        """One heartbeat now (the lock renews itself every `heartbeat_s`); False once it was taken over."""
        return self._lock.renew()

    def ensure_held(self) -> None:
        """Raise `LockLost` when another run took this artifact over (a lock that lost its heartbeat)."""
        try:
            self._lock.ensure_held()
        except LeaseLost as exc:
            raise LockLost(str(exc)) from None

    def release(self) -> None:
        self._lock.release()

    def __enter__(self) -> ArtifactLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


# --------------------------------------------------------------------------- finalisation

FINALIZED_FILE = "finalized.json"


def write_finalized(root: Path, item_ids: list[str]) -> None:
    """Mark that the merged outputs reflect exactly these items (all planned ones)."""
    body = json.dumps({"items_sha256": stable_hash(sorted(item_ids))})
    storage_for(root).put(FINALIZED_FILE, body.encode())


def read_finalized(root: Path) -> str | None:
    try:
        return json.loads(storage_for(root).read(FINALIZED_FILE))["items_sha256"]
    except (FileNotFoundError, json.JSONDecodeError, KeyError, TypeError):
        return None
