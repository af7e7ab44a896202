"""A node-local cache of whole feature shard files (`data.cache_dir`, `data.cache_limit_gb`).

The decoder's loader reads one segment at a time from shard files of k segments; fed from an
object store (or a slow shared file system) each read would be a remote request. Instead whole
shard files are fetched to a node-local disk ahead of need and read there with the same
`preadv` as a local cache, so a batch is the same bytes with or without this cache, for any
cache size.

```
{cache_dir}/{hash of the artifact root}/      cache_dir: absolute, or relative to the node's scratch
  {key}              a shard file, byte for byte the object at `{root}/{key}`
  {key}.fill         its fill record: {size, version, sha256} of what was downloaded
  .{key}.lock        flock'ed while one process fills (or evicts) it
  .evict.lock        flock'ed while a process makes room
```

- **fill**: under the shard's flock, download to a temporary file, check it against the
  expected stamp (the size, and the ETag/mtime when the caller gives one: what the completion
  record or the listing says the artifact holds), rename it in, write its fill record. A second
  process that wants the same shard waits on the flock and then finds it filled: one download
  per shard per node, whatever the number of workers.
- **hit**: the file's size and mtime still those of its fill record; otherwise (a corrupted or
  truncated copy) it is fetched again. A reader that finds a damaged shard (its index checksum)
  calls `invalidate`.
- **evict**: least recently used first (the access time each hit sets), down to
  `limit_bytes`, never the shard being filled; a full disk (ENOSPC) evicts everything else and
  retries once, then fails naming the folder.
- **prefetch**: `prefetch(keys)` fetches up to `depth` shards in background threads.

A relative `cache_dir` is resolved in the process that opens the cache, against that node's
scratch folder (`storage.scratch_root()`): one setting then names a folder on each node's own
disk, wherever each node keeps its scratch (`node_cache_folder`).
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

from .storage import Stamp, Storage, flock, scratch_root, storage_for

log = logging.getLogger(__name__)

FILL_SUFFIX = ".fill"


class NodeCacheError(OSError):
    """The node cache cannot hold a shard (too small, disk full); the message names the folder."""


def node_cache_folder(cache_dir: str | os.PathLike) -> Path:
    """`data.cache_dir` on this node: an absolute path as it is (`~` is this node's home), a
    relative one under this node's scratch folder. Resolved here, on the worker, because the
    driver's scratch is another node's disk."""
    folder = Path(os.path.expanduser(os.fspath(cache_dir)))
    return folder if folder.is_absolute() else scratch_root() / folder


class NodeCache:
    @classmethod
    def open(cls, root, settings) -> NodeCache:
        """The node cache of the shard files under `root` (a feature cache), from the settings the
        pipeline hands its workers: {cache_dir, limit_bytes, depth} (stages/common.py
        `node_cache_settings`)."""
        return cls(storage_for(root), settings["cache_dir"], int(settings["limit_bytes"]), settings.get("depth", 2))

    def __init__(self, storage: Storage, cache_dir: str | os.PathLike, limit_bytes: int, depth: int = 2):
        if limit_bytes <= 0:
            raise ValueError(f"data.cache_limit_gb must be positive, got {limit_bytes} bytes")
        self.storage = storage
        self.folder = node_cache_folder(cache_dir) / hashlib.sha256(storage.url.encode()).hexdigest()[:16]
        self.folder.mkdir(parents=True, exist_ok=True)
        self.limit_bytes = int(limit_bytes)
        self.downloads = 0  # shards this process downloaded (tests and the benchmark read it)
        self.hits = 0
        self._pool = ThreadPoolExecutor(max_workers=max(1, depth), thread_name_prefix="node-cache")
        self._pending: dict[str, Future] = {}
        self._guard = threading.Lock()

    # ----------------------------------------------------------------- paths and locks

    def local(self, key: str) -> Path:
        return self.folder / key

    def _flock(self, name: str):
        return flock(self.folder / name)

    def _lock_name(self, key: str) -> str:
        head, _, name = key.rpartition("/")
        return f"{head}/.{name}.lock" if head else f".{name}.lock"

    # ----------------------------------------------------------------- the cache

    def _valid(self, key: str, expected: Stamp | None) -> bool:
        path = self.local(key)
        try:
            st = os.stat(path)
            fill = json.loads(path.with_name(path.name + FILL_SUFFIX).read_text())
        except (OSError, ValueError):
            return False
        if st.st_size != fill.get("size") or st.st_mtime_ns != fill.get("mtime_ns"):
            return False  # changed since it was filled: a damaged copy
        if expected is not None:
            if expected.size != fill.get("size"):
                return False
            if expected.version and fill.get("version") and expected.version != fill.get("version"):
                return False  # the object was replaced since this copy was made
        return True

    def fetch(self, key: str, expected: Stamp | None = None) -> Path:
        """The local file of `key`, downloaded first when it is not (validly) cached."""
        with self._guard:
            pending = self._pending.get(key)
        if pending is not None:
            pending.result()
        if self._valid(key, expected):
            self._touch(key)
            self.hits += 1
            return self.local(key)
        with self._flock(self._lock_name(key)):
            if self._valid(key, expected):  # another process filled it while we waited
                self._touch(key)
                self.hits += 1
                return self.local(key)
            self._fill(key, expected)
        return self.local(key)

    def _touch(self, key: str) -> None:
        path = self.local(key)
        try:
            os.utime(path, ns=(time.time_ns(), os.stat(path).st_mtime_ns))  # access time: the LRU order
        except OSError:
            pass

    def _fill(self, key: str, expected: Stamp | None) -> None:
        data, stamp = self.storage.read_stamped(key)
        if expected is not None and (
            stamp.size != expected.size or (expected.version and stamp.version != expected.version)
        ):
            raise NodeCacheError(
                errno.EIO,
                f"{self.storage.describe(key)}: holds {stamp.size} bytes (version {stamp.version}), its record "
                f"says {expected.size} bytes (version {expected.version}); it was replaced or damaged since it "
                "was written: run validate, then rerun the stage that wrote it",
            )
        # room is made and the file written under one cache-wide flock, so fills running side by
        # side (threads, processes) never overshoot the limit together; downloads stay parallel
        with self._flock(".evict.lock"):
            self._make_room(len(data), keep=key)
            self._write(key, data, stamp)
        self.downloads += 1

    def _write(self, key: str, data: bytes, stamp: Stamp) -> None:
        path = self.local(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}.{threading.get_ident()}")
        for attempt in (0, 1):
            try:
                with open(tmp, "wb") as fh:
                    fh.write(data)
                break
            except OSError as exc:
                tmp.unlink(missing_ok=True)
                if exc.errno not in (errno.ENOSPC, errno.EDQUOT) or attempt:
                    raise NodeCacheError(
                        exc.errno,
                        f"{self.folder}: cannot store {key} ({len(data)} bytes): {exc.strerror}; free the disk or "
                        "point data.cache_dir at a larger one",
                    ) from None
                self._make_room(len(data), keep=key, limit=0)  # the disk is fuller than the limit says
        os.replace(tmp, path)
        st = os.stat(path)
        fill = {
            "size": int(st.st_size),
            "mtime_ns": int(st.st_mtime_ns),
            "version": stamp.version,
            "sha256": hashlib.sha256(data).hexdigest(),
        }
        path.with_name(path.name + FILL_SUFFIX).write_text(json.dumps(fill))

    def invalidate(self, key: str) -> None:
        """Drop a cached copy a reader found damaged; the next `fetch` downloads it again."""
        path = self.local(key)
        with self._flock(self._lock_name(key)):
            path.with_name(path.name + FILL_SUFFIX).unlink(missing_ok=True)
            path.unlink(missing_ok=True)

    def cached(self) -> list[tuple[float, int, Path]]:
        """(access time, size, file) of every cached shard."""
        out = []
        for folder, _, files in os.walk(self.folder):
            for name in files:
                if name.startswith(".") or name.endswith(FILL_SUFFIX):
                    continue
                path = Path(folder) / name
                try:
                    st = os.stat(path)
                except FileNotFoundError:
                    continue
                out.append((st.st_atime_ns / 1e9, int(st.st_size), path))
        return out

    def _make_room(self, incoming: int, keep: str, limit: int | None = None) -> None:
        limit = self.limit_bytes if limit is None else limit
        if incoming > self.limit_bytes:
            raise NodeCacheError(
                errno.ENOSPC,
                f"{self.folder}: a shard of {incoming} bytes does not fit data.cache_limit_gb "
                f"({self.limit_bytes / 1e9:g} GB); raise the limit above one shard",
            )
        files = sorted(self.cached())  # the caller holds .evict.lock
        total = sum(size for _, size, _ in files)
        for _, size, path in files:
            if total + incoming <= limit:
                break
            if path == self.local(keep):
                continue
            path.with_name(path.name + FILL_SUFFIX).unlink(missing_ok=True)
            path.unlink(missing_ok=True)  # a reader that has it open keeps reading it
            total -= size

    # ----------------------------------------------------------------- prefetch

    def prefetch(self, keys, expected: dict[str, Stamp] | None = None) -> None:
        """Fetch `keys` in the background (up to `depth` at a time), in order."""
        for key in keys:
            with self._guard:
                if key in self._pending and not self._pending[key].done():
                    continue
                self._pending[key] = self._pool.submit(self._prefetch_one, key, (expected or {}).get(key))

    def _prefetch_one(self, key: str, expected: Stamp | None) -> None:
        try:
            if not self._valid(key, expected):
                with self._flock(self._lock_name(key)):
                    if not self._valid(key, expected):
                        self._fill(key, expected)
        finally:
            with self._guard:
                self._pending.pop(key, None)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
