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
import shutil
import socket
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cache_schema import records
from cache_schema.errors import ArtifactError, file_sha256, stable_hash  # noqa: F401 (re-exported)
from cache_schema.layout import ARTIFACT_META, KNOWN_SCHEMAS
from cache_schema.lease import Lease, LeaseHeld, LeaseLost
from cache_schema.storage import MissingObject, is_object_url, storage_for

log = logging.getLogger(__name__)

DONE_DIR = records.DONE_DIR
FAILURES_FILE = "failures.json"
RUNS_DIR = "runs"
LOCK_FILE = ".lock"


class ProvenanceMismatch(ArtifactError):
    pass


class LockHeld(ArtifactError):
    pass


class LockLost(ArtifactError):
    """This run's lock or lease was taken over: it stops writing."""


class DamagedMeta(ArtifactError):
    """An artifact.json that cannot be read; `force=true` rebuilds the artifact."""


atomic_write_text = records.atomic_write_text  # one durable small-file write, shared with records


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
    """The artifact's completion index (reconciled with `done/`), cached while `done/` is unchanged.
    On an object store (no folder mtime) each call reconciles: one listing and the new records."""
    if is_object_url(root):
        return records.CompletionIndex.load(str(root))
    key = str(Path(root).resolve())
    try:
        mtime = (Path(root) / DONE_DIR).stat().st_mtime_ns
    except FileNotFoundError:
        _INDEXES.pop(key, None)
        return records.CompletionIndex(Path(root), records.INDEX_SCHEMA.empty_table())
    cached = _INDEXES.get(key)
    if cached is not None and cached[0] == mtime:
        return cached[1]
    index = records.CompletionIndex.load(root)
    after = (Path(root) / DONE_DIR).stat().st_mtime_ns
    # A folder changed less than a second ago may change again within its mtime's granularity:
    # trust the cache only for a folder that had been quiet.
    if time.time_ns() - after > 1_000_000_000:
        _INDEXES[key] = (after, index)
    else:
        _INDEXES.pop(key, None)
    return index


def forget_index(root: Path) -> None:
    if not is_object_url(root):
        _INDEXES.pop(str(Path(root).resolve()), None)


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
    on_store = is_object_url(root)
    root = root if on_store else Path(root)
    if not on_store:
        _finish_interrupted_clear(root)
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
    if not on_store:
        root.mkdir(parents=True, exist_ok=True)
    write_meta(root, wanted)
    return wanted, True


# Names an artifact folder may hold before its artifact.json exists: the lock, and what an
# interrupted `write_meta` or `clear_artifact` left.
_TRASH_PREFIX = ".deleting-"


def _ours_without_meta(name: str) -> bool:
    return _is_lock_file(name) or name.startswith(f".{ARTIFACT_META}.tmp") or name.startswith(_TRASH_PREFIX)


def _is_lock_file(name: str) -> bool:
    """The lock, its guard and a lock being written: never moved or deleted by `clear_artifact`."""
    return name in (LOCK_FILE, f"{LOCK_FILE}.guard") or name.startswith(f".{LOCK_FILE}.tmp")


def _looks_like_an_artifact(root: Path) -> bool:
    """A folder with a (damaged) artifact.json and the records only this module writes."""
    return any((root / name).exists() for name in (DONE_DIR, RUNS_DIR, FINALIZED_FILE, FAILURES_FILE))


def _refuse_foreign(root) -> None:
    """Refuse a folder (or an object-store prefix) without `artifact.json` that holds anything else
    than what this module leaves there: it is not ours, so it is never adopted (and so never
    deleted later). One listing of its top level on either storage (`Storage.list_dir`: one scandir,
    or one delimited LIST request, never a walk of what may be a large foreign tree)."""
    store = storage_for(root)
    local = store.local_path()
    if local is not None and not local.is_dir():
        if local.exists():
            raise ArtifactError(f"{root}: exists and is not a folder; move it away or choose another paths.root")
        return
    files, folders = store.list_dir("")
    foreign = sorted(name for name in [*files, *folders] if not _ours_without_meta(name))
    if foreign:
        shown = ", ".join(foreign[:5]) + (", ..." if len(foreign) > 5 else "")
        what = "files" if local is not None else "objects"
        raise ArtifactError(
            f"{root}: exists, holds {what} ({shown}) and no {ARTIFACT_META}, so it is not an artifact of this "
            "project; it is left alone. Move it away or choose another paths.root."
        )


def _clear_prefix(root: str) -> None:
    """`clear_artifact` on an object store (no rename): the completion records go first, so an
    interrupted clear leaves an artifact whose items are simply not done; `artifact.json` last."""
    store = storage_for(root)
    keys = [k for k in store.list() if not _is_lock_file(k)]
    order = sorted(keys, key=lambda k: (not k.startswith(f"{DONE_DIR}/"), k == ARTIFACT_META, k))
    for key in order:
        store.delete(key)


def clear_artifact(root: Path) -> None:
    """Delete everything in the artifact folder except the lock we hold; call with the lock held.

    The delete cannot be left half done: `artifact.json` moves first (one atomic rename) into a
    trash folder inside the artifact, which from then on is no artifact at all; everything else
    follows by rename (a symbolic link moves as a link, never followed), then the trash goes.
    A delete interrupted at any point is finished by the next `open_or_create`.
    """
    if is_object_url(root):
        return _clear_prefix(str(root))
    root = Path(root)
    trash = root / f"{_TRASH_PREFIX}{os.getpid()}-{time.time_ns()}"
    trash.mkdir()
    if (root / ARTIFACT_META).exists():
        os.rename(root / ARTIFACT_META, trash / ARTIFACT_META)
    _finish_interrupted_clear(root)


def _finish_interrupted_clear(root: Path) -> None:
    """Finish a `clear_artifact` that was interrupted: empty a committed trash, drop any trash."""
    if not root.is_dir():
        return
    trashes = [c for c in root.iterdir() if c.name.startswith(_TRASH_PREFIX) and c.is_dir() and not c.is_symlink()]
    if not trashes:
        return
    committed = [t for t in trashes if (t / ARTIFACT_META).exists()]
    if committed:  # artifact.json was moved out: the rest of the folder goes after it
        for child in root.iterdir():
            if not _is_lock_file(child.name) and child not in trashes:
                os.rename(child, committed[0] / child.name)
    for trash in trashes:
        shutil.rmtree(trash)  # never follows a symbolic link inside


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
    return store.local_path(FAILURES_FILE) or store.describe(FAILURES_FILE)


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
    return store.local_path(key) or store.describe(key)


def read_run_records(root: Path) -> list[dict]:
    store = storage_for(root)
    keys = sorted(k for k in store.list(RUNS_DIR) if k.endswith(".json") and "/." not in k)
    return [json.loads(store.read(k)) for k in keys]


# --------------------------------------------------------------------------- the writer lock


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return pid > 0
    return True


def _process_start(pid: int) -> str | None:
    """When process `pid` started (clock ticks since boot, /proc), to tell a reused pid apart."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


class ArtifactLock:
    """One writer per artifact: the `.lock` file names its holder (host, pid, start, a token).

    Every decision on the lock — create it, judge it stale, take it over, release it — is made
    under an exclusive `flock` of a guard file beside it (`.lock.guard`, never deleted), so two
    runs can never both win; the lock file itself is always written whole (a temporary file
    renamed over it), so no reader sees it empty. A holder on this host is stale only when its
    process is gone (a stopped or slow process keeps its lock, whatever its heartbeat says); a
    holder on another host, only when its heartbeat (touched every `heartbeat_s`) is older than
    `stale_after_s`, which must be at least three heartbeats. Unreadable lock contents are
    taken over with a warning.
    """

    def __init__(self, root: Path, heartbeat_s: float = 10.0, stale_after_s: float = 120.0):
        if stale_after_s < 3 * heartbeat_s:
            raise ArtifactError(
                f"lock_stale_after_s={stale_after_s:g} is below three heartbeats ({3 * heartbeat_s:g} s): a live "
                f"writer on another host would lose its lock; use lock_stale_after_s={3 * heartbeat_s:g} or more"
            )
        # On an object store: a lease (cache_schema/lease.py), the same contract without flock
        self._lease = Lease(storage_for(root), "", heartbeat_s, stale_after_s) if is_object_url(root) else None
        if self._lease is not None:
            self.path = storage_for(root).describe(LOCK_FILE)
            return
        self.path = Path(root) / LOCK_FILE
        self.guard_path = Path(root) / f"{LOCK_FILE}.guard"
        self.heartbeat_s = heartbeat_s
        self.stale_after_s = stale_after_s
        self.token = f"{socket.gethostname()}-{os.getpid()}-{time.time_ns()}-{threading.get_ident()}"
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _guard(self):
        import fcntl  # local: POSIX only, like the rest of the pipeline

        class _Guard:
            def __enter__(guard):
                self.path.parent.mkdir(parents=True, exist_ok=True)
                guard.fd = os.open(self.guard_path, os.O_CREAT | os.O_RDWR, 0o644)
                fcntl.flock(guard.fd, fcntl.LOCK_EX)
                return guard

            def __exit__(guard, *exc):
                fcntl.flock(guard.fd, fcntl.LOCK_UN)
                os.close(guard.fd)

        return _Guard()

    def holder(self) -> dict | None:
        """The lock's holder as recorded, or None when there is no lock or its contents are unreadable."""
        try:
            body = json.loads(self.path.read_text())
        except (OSError, ValueError):  # ValueError: bad JSON or bad UTF-8
            return None
        return body if isinstance(body, dict) else None

    def _is_stale(self, holder: dict | None) -> bool:
        if holder is None:  # unreadable: always written whole, so this is damage, not a writer at work
            return True
        pid = holder.get("pid")
        if not isinstance(pid, int) or isinstance(pid, bool):
            return True
        if holder.get("host") == socket.gethostname():
            if not _pid_alive(pid):
                return True
            started = holder.get("process_start")
            return started is not None and _process_start(pid) not in (None, started)  # pid reused
        try:
            age = time.time() - self.path.stat().st_mtime
        except FileNotFoundError:
            return True
        return age > self.stale_after_s

    def acquire(self) -> ArtifactLock:
        if self._lease is not None:
            try:
                self._lease.acquire()
            except LeaseHeld as exc:
                raise LockHeld(str(exc)) from None
            return self
        me = {
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "process_start": _process_start(os.getpid()),
            "started": time.strftime("%Y-%m-%d %H:%M:%S"),
            "started_unix": time.time(),
            "token": self.token,
        }
        with self._guard():
            if self.path.exists() or self.path.is_symlink():
                holder = self.holder()
                if not self._is_stale(holder):
                    raise LockHeld(
                        f"{self.path.parent}: another run is writing this artifact (host "
                        f"{holder.get('host')}, pid {holder.get('pid')}, started {holder.get('started')}). "
                        f"Wait for it, or if that run is gone, delete {self.path}."
                    )
                log.warning("taking over stale lock %s (holder %s)", self.path, holder)
            atomic_write_text(self.path, json.dumps(me))
        self._thread = threading.Thread(target=self._beat, daemon=True)
        self._thread.start()
        return self

    def _mine(self) -> bool:
        holder = self.holder()
        return holder is not None and holder.get("token") == self.token

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            if not self._mine():
                log.error("%s: this run no longer holds the lock (holder now %s)", self.path, self.holder())
                return
            try:
                os.utime(self.path)
            except FileNotFoundError:
                return

    def ensure_held(self) -> None:
        """Raise `LockLost` when another run took this artifact over (a lease that lost its heartbeat)."""
        if self._lease is not None:
            try:
                self._lease.ensure_held()
            except LeaseLost as exc:
                raise LockLost(str(exc)) from None
        elif self._thread is not None and not self._mine():
            raise LockLost(f"{self.path}: another run took this artifact's lock over; this run stopped writing")

    def release(self) -> None:
        if self._lease is not None:
            self._lease.release()
            return
        self._stop.set()
        with self._guard():
            if self._mine():
                self.path.unlink(missing_ok=True)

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
