"""`MemoryStorage`: a root held in one process's memory, with an object store's semantics.

For unit tests of code written against `Storage` (and the contract test that holds every
implementation to one behaviour): whole puts, create-if-absent, compare-and-swap on a version
that changes with every write, '/'-separated keys and folders that exist only while an object
lies under them. Versions look like ETags (`"m<n>"`), so code that treats an ETag and a disk
mtime differently sees the object-store case. Thread-safe; nothing is shared across processes.
"""

from __future__ import annotations

import itertools
import threading
import time

from .base import Stamp, Storage
from .errors import MissingObject, ObjectExists, VersionMismatch
from .lease import Lease


class MemoryStorage(Storage):
    """A dict of key -> (bytes, stamp) behind the `Storage` interface."""

    def __init__(self, url: str = "memory://test"):
        self.url = url.rstrip("/")
        self._objects: dict[str, tuple[bytes, Stamp]] = {}
        self._versions = itertools.count(1)
        self._mutex = threading.Lock()
        self.requests = 0  # as ObjectStorage counts them: one per operation, one per listing

    def _stamped(self, data: bytes) -> Stamp:
        return Stamp(len(data), f'"m{next(self._versions)}"', time.time_ns())

    def _get(self, key: str) -> tuple[bytes, Stamp]:
        found = self._objects.get(key)
        if found is None:
            raise MissingObject(f"{self.describe(key)}: not found")
        return found

    def read_stamped(self, key: str) -> tuple[bytes, Stamp]:
        self.requests += 1
        with self._mutex:
            return self._get(key)

    def read_range(self, key: str, start: int, length: int) -> bytes:
        self.requests += 1
        with self._mutex:
            data, _ = self._get(key)
        return data[start : start + max(length, 0)]

    def stat(self, key: str) -> Stamp | None:
        self.requests += 1
        with self._mutex:
            found = self._objects.get(key)
        return None if found is None else found[1]

    def modified(self, key: str) -> float | None:
        found = self.stat(key)
        return None if found is None else found.mtime_ns / 1e9

    def put(self, key: str, data: bytes) -> Stamp:
        self.requests += 1
        data = bytes(data)
        with self._mutex:
            stamp = self._stamped(data)
            self._objects[key] = (data, stamp)
        return stamp

    def create(self, key: str, data: bytes) -> Stamp:
        self.requests += 1
        data = bytes(data)
        with self._mutex:
            if key in self._objects:
                raise ObjectExists(f"{self.describe(key)}: already exists")
            stamp = self._stamped(data)
            self._objects[key] = (data, stamp)
        return stamp

    def swap(self, key: str, data: bytes, expected: Stamp) -> Stamp:
        self.requests += 1
        data = bytes(data)
        with self._mutex:
            found = self._objects.get(key)
            if found is None:
                raise MissingObject(f"{self.describe(key)}: gone before it could be replaced")
            if found[1].version != expected.version:
                raise VersionMismatch(f"{self.describe(key)}: changed since it was read")
            stamp = self._stamped(data)
            self._objects[key] = (data, stamp)
        return stamp

    def list(self, prefix: str = "") -> dict[str, Stamp]:
        self.requests += 1
        prefix = prefix.strip("/")
        with self._mutex:
            items = sorted(self._objects.items())
        return {k: s for k, (_, s) in items if not prefix or k == prefix or k.startswith(prefix + "/")}

    def delete(self, key: str) -> None:
        self.requests += 1
        with self._mutex:
            self._objects.pop(key, None)

    def list_dir(self, prefix: str = "") -> tuple[list[str], list[str]]:
        prefix = prefix.strip("/")
        files, folders = set(), set()
        for key in self.list(prefix):
            if prefix and not key.startswith(prefix + "/"):
                continue  # the object named `prefix` itself
            head, sep, _ = key[len(prefix) + 1 if prefix else 0 :].partition("/")
            (folders if sep else files).add(head)
        return sorted(files), sorted(folders)

    def lock(self, prefix: str = "", heartbeat_s: float = 10.0, stale_after_s: float = 120.0) -> Lease:
        return Lease(self, prefix, heartbeat_s, stale_after_s)
