"""Inputs on an object store, read item by item: a dataset's files, a weights folder, the MANO pair.

Two ways in, both through node-local scratch because the readers (PyAV, tarfile, h5py, PIL,
numpy, diffusers) open files:

- `fetched(loc)`: one file for the time of one read. A local path is itself; an object is
  downloaded into a fresh folder under `<scratch>/items/` and removed when the `with` ends. A
  decode item fetches only its own sequence's files this way, so what one item holds on scratch
  is bounded by its sequence (and each object by `storage.stage_limit_gb`), and nothing outlives
  the read. Listing a dataset (`ObjectPath.iterdir`, `is_dir`, `glob`) costs list requests only.
- `stage_tree(loc)`: a folder kept on this node across runs (the backbone folder, the MANO pair):
  staged once into `<scratch>/trees/`, each object's (size, ETag) and the SHA-256 of the bytes
  written recorded beside the copy. A later call lists the objects (one listing) and reuses the
  copy while every (size, ETag) matches and every staged file still has its recorded size; an
  object replaced since (a new ETag) is fetched again, alone. `expected_sha256` (what the driver
  recorded in provenance) is checked against the bytes staged, so a node never computes with
  other weights than the ones the run's identity names.

A reader that seeks (PyAV on an MP4, `tarfile` on a clip, h5py on an episode's labels) can
instead take `open_input(loc)`: a file object over ranged reads of aligned 256 kB blocks, each
block fetched once while this process keeps it, so a probe reads a container's header and index
and a decode reads only the members it asks for.

Downloads go by ranged reads of `CHUNK` bytes (any `Storage` has `read_range`), hashed as they
arrive: a multi-GB weights file never sits in memory whole.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from .errors import MissingObject, StorageError
from .path import Location, ObjectPath, location
from .scratch import SCRATCH_ENV, STAGE_LIMIT_ENV, scratch_root, scratch_tag, stage_limit_bytes

CHUNK = 64 << 20  # bytes per ranged read while downloading (bounded memory; few requests)
TREE_STAMPS = ".tree.json"  # beside a staged tree: {key: [size, version, sha256]}


def read_input(loc: str | os.PathLike | ObjectPath) -> bytes:
    """A whole (small) input file's bytes: a local read, or one GET."""
    loc = location(loc)
    if isinstance(loc, Path):
        return loc.read_bytes()
    return loc.storage.read(loc.key)


BLOCK = 256 << 10  # a file object over ranged reads fetches aligned blocks of this size
BLOCKS_KEPT = 256  # blocks (64 MB) this process keeps, by (URL, ETag, block): reread without a request


class _Blocks:
    """The blocks last read by this process's `RangeFile`s, least recently used dropped first.
    Keyed by the object's ETag as well, so a replaced object is never served from old blocks.
    A reader that seeks back (tarfile's member headers, h5py's B-tree, PyAV's index at the end of
    an MP4) or opens one object twice in an item (frames, then labels) costs each block once."""

    def __init__(self, limit: int):
        import collections
        import threading

        self.limit, self.kept, self.lock = limit, collections.OrderedDict(), threading.Lock()

    def get(self, key):
        with self.lock:
            found = self.kept.get(key)
            if found is not None:
                self.kept.move_to_end(key)
            return found

    def put(self, key, data: bytes) -> None:
        with self.lock:
            self.kept[key] = data
            while len(self.kept) > self.limit:
                self.kept.popitem(last=False)


_BLOCKS = _Blocks(BLOCKS_KEPT)


def forget_blocks() -> None:
    """Empty this process's block cache (a test or benchmark measuring an item as a fresh worker)."""
    with _BLOCKS.lock:
        _BLOCKS.kept.clear()


class RangeFile(io.RawIOBase):
    """One object as a seekable, read-only raw file over ranged GETs of aligned `BLOCK`s (one
    per block not yet in this process's block cache). Its size and ETag are taken once (one
    HEAD); `requests` and `bytes_read` count what it cost."""

    def __init__(self, loc: ObjectPath):
        found = loc.storage.stat(loc.key)
        if found is None:
            raise FileNotFoundError(2, "No such file or directory", str(loc))
        self.loc, self.size, self.version = loc, int(found.size), found.version
        self.position, self.requests, self.bytes_read = 0, 0, 0
        self.name = str(loc)

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self.position, io.SEEK_END: self.size}[whence]
        self.position = max(0, base + int(offset))
        return self.position

    def tell(self) -> int:
        return self.position

    def _block(self, index: int) -> bytes:
        key = (self.loc.url, self.version, index)
        data = _BLOCKS.get(key)
        if data is None:
            start = index * BLOCK
            data = self.loc.storage.read_range(self.loc.key, start, min(BLOCK, self.size - start))
            self.requests += 1
            self.bytes_read += len(data)
            _BLOCKS.put(key, data)
        return data

    def readinto(self, buffer) -> int:
        view, done = memoryview(buffer).cast("B"), 0
        while done < len(view) and self.position < self.size:
            index, within = divmod(self.position, BLOCK)
            data = self._block(index)[within:]
            if not data:
                break  # the object is shorter than its HEAD said (replaced meanwhile)
            n = min(len(data), len(view) - done)
            view[done : done + n] = data[:n]
            done += n
            self.position += n
        return done


def open_input(loc: str | os.PathLike | ObjectPath):
    """A seekable binary file object for an input: `open(path, "rb")` on disk, a buffered
    `RangeFile` (ranged GETs of aligned blocks, each fetched once while cached) on a store."""
    loc = location(loc)
    if isinstance(loc, Path):
        return open(loc, "rb")
    return io.BufferedReader(RangeFile(loc), buffer_size=64 << 10)


def _too_large(loc, size: int, limit: int) -> StorageError:
    return StorageError(
        f"{loc}: {size / 1e9:.2f} GB is more than the {limit / 1e9:.2f} GB one input may take on node-local "
        f"scratch ({scratch_root()}); raise storage.stage_limit_gb ({STAGE_LIMIT_ENV}) on a larger disk "
        f"(storage.scratch_dir, {SCRATCH_ENV}), or put the input on a disk every node mounts"
    )


def download(storage, key: str, size: int, dest: Path) -> str:
    """Write object `key` (`size` bytes, as listed) to the local file `dest` by ranged reads;
    return the SHA-256 of the bytes written. A short object (replaced while read) is an error."""
    digest = hashlib.sha256()
    dest.parent.mkdir(parents=True, exist_ok=True)
    with open(dest, "wb") as out:
        offset = 0
        while offset < size:
            data = storage.read_range(key, offset, min(CHUNK, size - offset))
            if not data:
                break
            out.write(data)
            digest.update(data)
            offset += len(data)
    if offset != size:
        raise StorageError(f"{storage.describe(key)}: {offset} of {size} bytes arrived (replaced while read?); retry")
    return digest.hexdigest()


@contextlib.contextmanager
def fetched(loc: str | os.PathLike | ObjectPath, limit_bytes: int | None = None) -> Iterator[Path]:
    """A local file holding `loc`'s bytes for the time of a `with` block.
    On disk `path` is `loc`; on an object store a copy under `<scratch>/items/`, removed at the
    end of the block (an exception included). A missing object raises `FileNotFoundError` naming
    the URL, as `open` would for a missing file, so the readers' messages stay what they are."""
    loc = location(loc)
    if isinstance(loc, Path):
        yield loc
        return
    storage = loc.storage
    found = storage.stat(loc.key)
    if found is None:
        raise FileNotFoundError(2, "No such file or directory", str(loc))
    limit = stage_limit_bytes() if limit_bytes is None else limit_bytes
    if found.size > limit:
        raise _too_large(loc, found.size, limit)
    base = scratch_root() / "items"
    base.mkdir(parents=True, exist_ok=True)
    folder = Path(tempfile.mkdtemp(prefix=f"{scratch_tag(loc)}-", dir=base))
    try:
        path = folder / (loc.name or "object")
        download(storage, loc.key, found.size, path)
        yield path
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def tree_listing(loc: ObjectPath) -> dict[str, list]:
    """{key under `loc`: [size, version]} of every object there (one listing), or the object
    itself under the key "" when `loc` names one object."""
    listing = loc.rglob_files()
    if not listing:
        single = loc.storage.stat(loc.key)
        listing = {"": single} if single is not None else {}
    if not listing:
        raise MissingObject(f"{loc}: not found (no object, and no objects under it)")
    return {k: [s.size, s.version] for k, s in sorted(listing.items())}


def stage_tree(
    loc: str | os.PathLike | ObjectPath, expected_sha256: dict[str, str] | None = None, limit_bytes: int | None = None
) -> Location:
    """This node's copy of the folder (or file) `loc`, kept across runs under `<scratch>/trees/`
    and reused while its objects keep their (size, ETag); a local `loc` is returned as it is.
    Only the objects whose stamp changed since the copy was made are fetched again.
    `expected_sha256` ({key under loc: hex}) names what the bytes must hash to: a staged file
    that does not is refused by name (the object changed since the run recorded its identity)."""
    loc = location(loc)
    if isinstance(loc, Path):
        return loc
    wanted = tree_listing(loc)
    limit = stage_limit_bytes() if limit_bytes is None else limit_bytes
    total = sum(size for size, _ in wanted.values())
    if total > limit:
        raise _too_large(loc, total, limit)
    home = scratch_root() / "trees" / scratch_tag(loc)
    target = home / (loc.name or loc.bucket)
    stamps_file = home / TREE_STAMPS
    try:
        staged = json.loads(stamps_file.read_text())
    except (OSError, ValueError):
        staged = {}
    fresh: dict[str, list] = {}
    home.mkdir(parents=True, exist_ok=True)
    for key, (size, version) in wanted.items():
        dest = target / key if key else target
        kept = staged.get(key)
        if kept and kept[:2] == [size, version] and dest.is_file() and dest.stat().st_size == size:
            fresh[key] = kept
            continue
        # a temporary name beside the file, renamed in: two processes staging at once each write whole
        tmp = dest.with_name(f".{dest.name}.{os.getpid()}.part")
        try:
            digest = download(loc.storage, f"{loc.key}/{key}".strip("/") if key else loc.key, size, tmp)
            os.replace(tmp, dest)
        finally:
            tmp.unlink(missing_ok=True)
        fresh[key] = [size, version, digest]
    for key in set(staged) - set(wanted):  # an object deleted since: its stale copy goes too
        (target / key if key else target).unlink(missing_ok=True)
    if fresh != staged:
        tmp = home / f".{TREE_STAMPS}.{os.getpid()}"
        tmp.write_text(json.dumps(fresh, sort_keys=True))
        os.replace(tmp, stamps_file)
    for key, digest in (expected_sha256 or {}).items():
        if key not in fresh:
            raise MissingObject(f"{loc / key if key else loc}: the run recorded it, but no such object now")
        if fresh[key][2] != digest:
            raise StorageError(
                f"{loc / key if key else loc}: its bytes hash to {fresh[key][2][:12]}…, not the {digest[:12]}… the "
                "run recorded; the object was replaced since: rerun so that its identity is recomputed"
            )
    return target


def tree_sha256(loc: str | os.PathLike | ObjectPath) -> dict[str, str]:
    """{key under loc: SHA-256} of this node's staged copy of `loc` (`stage_tree` first)."""
    loc = location(loc)
    stage_tree(loc)
    home = scratch_root() / "trees" / scratch_tag(loc)
    return {k: v[2] for k, v in json.loads((home / TREE_STAMPS).read_text()).items()}


def object_sha256(loc: str | os.PathLike | ObjectPath) -> str:
    """SHA-256 of one input's bytes by ranged reads of `CHUNK` bytes: no copy anywhere, bounded
    memory (a weights file's identity on the driver, which needs no local copy of the folder)."""
    loc = location(loc)
    if isinstance(loc, Path):
        from .local import LocalStorage

        return LocalStorage(loc.parent).sha256(loc.name)
    storage = loc.storage
    found = storage.stat(loc.key)
    if found is None:
        raise MissingObject(f"{loc}: not found")
    digest, offset = hashlib.sha256(), 0
    while offset < found.size:
        data = storage.read_range(loc.key, offset, min(CHUNK, found.size - offset))
        if not data:
            raise StorageError(f"{loc}: ends at {offset} of {found.size} bytes (replaced while read?); retry")
        digest.update(data)
        offset += len(data)
    return digest.hexdigest()
