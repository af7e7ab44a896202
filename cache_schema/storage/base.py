"""The one abstract storage every artifact root is opened as, and the stamp of one version.

`Storage` is the contract (tests/test_storage_contract.py holds every implementation to it):
keys are '/'-separated and relative to the root; `put` and `atomic_write` make an object
visible whole or not at all; `create` is create-if-absent; `swap` is compare-and-swap against
the `Stamp` the caller read. On top of these sit the operations an artifact needs and that
differ by where the bytes live — the writer lock, the clear of an artifact, a file's stamp,
durability of a folder — so that no code outside this package asks whether a root is local.
"""

from __future__ import annotations

import hashlib
import io
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from .errors import MissingObject, StorageError
from .scratch import scratch_root, scratch_tag

OBJECT_SCHEMES = ("s3", "gs", "az")  # the URL schemes `open_storage` takes to an object store
_SCHEME_ALIASES = {"gcs": "gs", "abfs": "az", "azure": "az"}


@dataclass(frozen=True)
class Stamp:
    """What identifies one version of an object: its size and its version string (ETag or
    version id on an object store, `st_mtime_ns` on disk)."""

    size: int
    version: str
    mtime_ns: int = field(default=0, compare=False)  # when it was written (whole seconds on S3), for ordering


def version_token(stamp: Stamp) -> int:
    """The int a completion record stores as a data file's 'mtime': `st_mtime_ns` on disk, a
    63-bit hash of the ETag (or version id) on an object store, so a record's stamp is size + ETag
    there, as docs/architecture.md §2.5 says, without changing the record's format."""
    if stamp.version.isdigit() and int(stamp.version) == stamp.mtime_ns:
        return int(stamp.mtime_ns)
    return int.from_bytes(hashlib.sha256(stamp.version.encode()).digest()[:8], "little") & (2**63 - 1)


# --------------------------------------------------------------------------- roots as text


def scheme_of(root: str | os.PathLike) -> str | None:
    """'s3', 'gs' or 'az' for an object-store URL, None for a local path."""
    text = root_text(root)
    if "://" not in text:
        return None
    scheme = text.split("://", 1)[0].lower()
    scheme = _SCHEME_ALIASES.get(scheme, scheme)
    if scheme == "file":
        return None
    if scheme not in OBJECT_SCHEMES:
        raise StorageError(
            f"{text}: unsupported storage scheme {scheme!r}; use a local path or one of "
            + ", ".join(f"{s}://bucket/prefix" for s in OBJECT_SCHEMES)
        )
    return scheme


def root_text(root) -> str:
    """A root as text: an `ObjectPath`'s URL (it has no `__fspath__`, on purpose), a path's string."""
    return root.url if type(root).__name__ == "ObjectPath" else os.fspath(root)


def is_object_url(root: str | os.PathLike) -> bool:
    return scheme_of(root) is not None


def join_key(*parts: str) -> str:
    """Join key parts with '/', dropping empty ones and stray slashes."""
    return "/".join(p.strip("/") for p in parts if p and p.strip("/"))


# --------------------------------------------------------------------------- the interface


class Storage:
    """The operations on one root; keys are relative, '/'-separated.

    An implementation provides the primitives (`read_stamped`, `read_range`, `stat`, `modified`,
    `put`, `create`, `swap`, `list`, `delete`, `list_dir`); the rest has a default built on them
    that an implementation overrides where its medium does better (a disk reads in place, fsyncs,
    renames and flocks).
    """

    url: str
    entries = "objects"  # what the root holds, for messages ("files" on disk)
    # The key under which a table stamp records this storage's version (tables.check_table), and
    # whether a version is a file's mtime (then the completion index does not keep it twice).
    version_field = "version"

    def describe(self, key: str = "") -> str:
        """The object's location for messages: `root/key` (never a credential)."""
        return f"{self.url.rstrip('/')}/{key}" if key else self.url

    def root_is_file(self) -> bool:
        """Whether the root itself is a file, where a folder was expected (only a disk has those)."""
        return False

    def where(self, key: str = ""):
        """The object's location as callers report it: a `Path` on disk, else its `describe` text."""
        return self.describe(key)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.url!r})"

    # ----------------------------------------------------------------- primitives

    def read(self, key: str) -> bytes:
        return self.read_stamped(key)[0]

    def read_stamped(self, key: str) -> tuple[bytes, Stamp]:
        """The bytes and the stamp of the same version (one request on an object store)."""
        raise NotImplementedError

    def read_range(self, key: str, start: int, length: int) -> bytes:
        raise NotImplementedError

    def stat(self, key: str) -> Stamp | None:
        raise NotImplementedError

    def exists(self, key: str) -> bool:
        return self.stat(key) is not None

    def modified(self, key: str) -> float | None:
        """When the object was last written (UNIX seconds, the store's clock), None when absent."""
        raise NotImplementedError

    def put(self, key: str, data: bytes) -> Stamp:
        """Write `key` whole: visible with all of `data` or not changed at all."""
        raise NotImplementedError

    def put_file(self, key: str, local) -> Stamp:
        """Upload a file staged on local scratch to `key`, visible whole or not at all."""
        with open(local, "rb") as fh:
            return self.put(key, fh.read())

    def create(self, key: str, data: bytes) -> Stamp:
        """Create-if-absent: `ObjectExists` when the key is taken."""
        raise NotImplementedError

    def swap(self, key: str, data: bytes, expected: Stamp) -> Stamp:
        """Compare-and-swap: replace `key` only while it is the version `expected` names
        (`VersionMismatch` otherwise; when it is gone, `MissingObject`, or `VersionMismatch` from
        a store that answers a conditional write on a missing key with 412)."""
        raise NotImplementedError

    def list(self, prefix: str = "") -> dict[str, Stamp]:
        """{key: stamp} of every object under `prefix` (recursively)."""
        raise NotImplementedError

    def delete(self, key: str) -> None:
        """Remove `key`; a missing key is not an error."""
        raise NotImplementedError

    def any_under(self, prefix: str) -> bool:
        """Whether some object lies under the folder `prefix` (one request on an object store)."""
        prefix = prefix.strip("/")
        return any(k.startswith(prefix + "/") for k in self.list(prefix)) if prefix else bool(self.list())

    def list_dir(self, prefix: str = "") -> tuple[list[str], list[str]]:
        """(names of the objects, names of the 'folders') directly under `prefix`, one level."""
        raise NotImplementedError

    def zarr_store(self, key: str = "", read_only: bool = False):
        """A zarr v3 store rooted at `key`."""
        raise NotImplementedError

    # ----------------------------------------------------------------- what an artifact needs

    @contextmanager
    def atomic_write(self, key: str) -> Iterator[IO[bytes]]:
        """`with storage.atomic_write(key) as fh:` write to `fh`; on a clean exit `key` holds the
        bytes, whole and durable; an exception leaves `key` as it was. For writers that want a
        file object (pyarrow, json.dump); `put` is the same for bytes in hand."""
        buffer = io.BytesIO()
        yield buffer
        self.put(key, buffer.getvalue())

    def read_with(self, key: str, from_file: Callable, from_bytes: Callable | None = None):
        """Read `key` with a library: `from_file(path)` on the file itself where the bytes are a
        local file (read in place, memory-mapped), else `from_bytes(data)` on the bytes of one
        read (by default `from_file` of a file object over them, for libraries that take either:
        pyarrow, torch.load). `MissingObject` when absent."""
        data = self.read(key)
        return from_bytes(data) if from_bytes is not None else from_file(io.BytesIO(data))

    @contextmanager
    def staged_folder(self, key: str, last: tuple[str, ...] = ()) -> Iterator[Path]:
        """`with storage.staged_folder(key) as folder:` fill the local `folder`; on a clean exit it
        is the folder `key`. Here (no rename) it is fresh node-local scratch whose files are each
        uploaded whole, the names in `last` after the others (a reader that checks for them sees
        the rest complete), then removed; a folder written again is rewritten file by file. On
        disk the folder is staged beside `key` and renamed in (`LocalStorage.staged_folder`). An
        exception writes nothing."""
        folder = Path(tempfile.mkdtemp(prefix=f"folder-{scratch_tag(self.describe(key))}-", dir=scratch_root()))
        try:
            yield folder
            files = sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())
            for rel in sorted(files, key=lambda rel: (rel in last, last.index(rel) if rel in last else 0, rel)):
                self.put_file(join_key(key, rel), folder / rel)
        finally:
            shutil.rmtree(folder, ignore_errors=True)

    def copy_in(self, key: str, local) -> Stamp:
        """Copy the local file `local` to `key`, whole; the file stays where it is (`put_file`
        may move a file staged on the same disk instead)."""
        return self.put_file(key, local)

    def work_folder(self, key: str) -> Path:
        """A local folder for files a library keeps beside the artifact (Ray Train's own storage,
        shards being written before their commit): the folder `key` itself on disk; here a folder
        on node-local scratch, one per root and key. Not created."""
        return scratch_root() / key.strip("./") / scratch_tag(self.url)

    def appendable(self, key: str) -> AppendedFile:
        """A local file to append to, whose bytes `key` holds after each `sync()`: here a copy on
        node-local scratch, filled at open with the object's bytes (a resumed writer keeps them)
        and uploaded whole at each `sync()`, as nothing can be appended to an object (one PUT per
        sync: a writer syncs at its checkpoints, not at every line); on disk the file itself
        (`LocalStorage.appendable`). `close()` syncs and removes the copy."""
        return StagedAppend(self, key)

    def open_reader(self, key: str) -> RangeReader:
        """`key` opened for reads by range (`pread`, `read_into`; `close` when done): here one
        ranged read per call; on disk an open file (`FileReader`). `MissingObject` (a
        `FileNotFoundError`) when absent."""
        return RangeReader(self, key)

    def restore_folder(self, key: str, marker: str) -> bool:
        """Put back the folder `key` that a `staged_folder` moved aside and a kill stopped before
        the new one was in (a copy holding `marker`); whether it did. Only a disk moves folders."""
        return False

    def sha256(self, key: str) -> str:
        """SHA-256 of the object's bytes."""
        return hashlib.sha256(self.read(key)).hexdigest()

    def version_of(self, stamp: Stamp):
        """A stamp's version in `version_field`'s terms (the ETag here; an int mtime on disk)."""
        return stamp.version

    def stamp(self, key: str) -> tuple[int, int]:
        """(size, version token) of an object just written, as a completion record stores it
        (`version_token`: `st_mtime_ns` on disk, a hash of the ETag on an object store)."""
        found = self.stat(key)
        if found is None:
            raise MissingObject(f"{self.describe(key)}: not found")
        return int(found.size), version_token(found)

    def stamps(self, keys: Iterable[str]) -> dict[str, Stamp | None]:
        """{key: its stamp now, None when absent} for many keys: one listing of the root here (a
        request per 1000 objects, not one per key); one stat per file on disk."""
        listing = self.list()
        return {key: listing.get(key) for key in keys}

    def identity(self) -> str:
        """The root's name, the same however it was spelled (a resolved path on disk), for caches."""
        return self.url

    def folder_version(self, prefix: str) -> int | None:
        """A number that changes whenever an entry is added to or removed from the folder `prefix`
        (its `st_mtime_ns` on disk); None when the folder is absent, or where folders have no
        version (an object store: a cache keyed on it must reconcile every time)."""
        return None

    def fsync(self, key: str, up_to=None) -> None:
        """Make the file `key` durable with the folder entries above it, up to the folder `up_to`
        (a path; default the file's own folder): fsync on disk; a completed write is durable here."""

    def flush(self, prefix: str = "") -> None:
        """Make what was created, renamed or deleted directly in the folder `prefix` durable (an
        fsync of the folder on disk; a completed request is durable on an object store)."""

    def clear(self, keep: Callable[[str], bool], commit: str, first: str = "") -> None:
        """Delete everything under the root except the names `keep` accepts (keys here, the
        top-level names on disk), such that an
        interrupted clear leaves no half artifact: here keys under `first/` go first (an artifact
        whose completion records are gone is simply not done) and `commit` last. A disk moves
        `commit` aside first instead, in one rename (`LocalStorage.clear`)."""
        keys = [k for k in self.list() if not keep(k)]
        order = sorted(keys, key=lambda k: (not (first and k.startswith(f"{first}/")), k == commit, k))
        for key in order:
            self.delete(key)

    def finish_clear(self, keep: Callable[[str], bool], commit: str) -> None:
        """Finish a `clear` that was interrupted (only a disk's clear has steps left to finish)."""

    def lock(self, prefix: str = "", heartbeat_s: float = 10.0, stale_after_s: float = 120.0):
        """The writer lock of the artifact at `prefix` (its `.lock`): an object with `acquire`
        (`LeaseHeld` when another run holds it), `renew`, `ensure_held` (`LeaseLost` once it was
        taken over), `release` and a `path` naming it. On disk a file decided under `flock`
        (`LocalStorage.lock`); elsewhere a lease kept by `create` and `swap` alone (storage/lease.py)."""
        raise NotImplementedError


class AppendedFile:
    """A file on disk appended to in place: `path` is the file, `sync` and `close` have nothing
    to upload (the writer's own flush puts its lines in the file)."""

    def __init__(self, path: Path):
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)

    def sync(self) -> None:
        pass

    def close(self) -> None:
        pass


class StagedAppend(AppendedFile):
    """`key` of a storage that cannot append (an object store), appended to through a copy on
    node-local scratch (`Storage.appendable`)."""

    def __init__(self, storage: Storage, key: str):
        self.storage, self.key = storage, key
        tag = scratch_tag(storage.describe(key))
        self._folder = Path(tempfile.mkdtemp(prefix=f"append-{tag}-", dir=scratch_root()))
        super().__init__(self._folder / Path(key).name)
        self.path.write_bytes(storage.read(key) if storage.exists(key) else b"")
        self._synced = self.path.stat().st_size

    def sync(self) -> None:
        size = self.path.stat().st_size
        if size != self._synced:  # nothing written since the last upload: no request
            self.storage.copy_in(self.key, self.path)
            self._synced = size

    def close(self) -> None:
        if self.path.exists():
            self.sync()
        shutil.rmtree(self._folder, ignore_errors=True)


class RangeReader:
    """One object read by ranges: one HEAD for its size and version, then a ranged read per call.
    `identity` (size, version) changes when the object is replaced: what a reader's cache of
    shard indices is keyed by."""

    def __init__(self, storage: Storage, key: str):
        found = storage.stat(key)
        if found is None:
            raise MissingObject(f"{storage.describe(key)}: not found")
        self.storage, self.name = storage, key
        self.size = int(found.size)
        self.identity = (found.size, found.version)

    def pread(self, length: int, offset: int) -> bytes:
        return self.storage.read_range(self.name, offset, length)

    def read_into(self, buffer: memoryview, offset: int, where: str) -> None:
        data = self.pread(len(buffer), offset)
        if len(data) != len(buffer):
            raise OSError(
                f"{where}: object ends {len(buffer) - len(data)} bytes early; the shard is truncated, re-extract"
            )
        buffer[:] = data

    def close(self) -> None:
        """Nothing held between requests."""
