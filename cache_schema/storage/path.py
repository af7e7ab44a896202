"""Locations: a file or folder of a run tree, as a `pathlib.Path` on disk or an `ObjectPath` on an
object store, and `locate`, which turns either into the (storage, key) the storage layer reads
and writes.

Why a path type rather than (storage, key) pairs everywhere: the stages and data classes join,
name and compare locations (`layout.features / "index.parquet"`, `.name`, `.parent`) far more
often than they read or write one. On a local root a location stays a `pathlib.Path`, so the code
that serves a disk is the code of before (same calls, same bytes); on an object store it is an
`ObjectPath`, which joins and names like a `PurePosixPath` and answers the few file questions
stages ask (exists, read/write whole, unlink, iterdir) through this layer. It deliberately has no
`__fspath__`: a library handed an `ObjectPath` where it wants a file fails loudly instead of
writing a folder named "s3:"; such call sites go through `locate` or the staging helpers of
storage/scratch.py.
"""

from __future__ import annotations

import os
from pathlib import Path

from .base import Stamp, Storage, is_object_url, scheme_of
from .errors import MissingObject, StorageError
from .local import LocalStorage
from .object import ObjectStorage, storage_for


class ObjectPath:
    """A location in an object store, `scheme://bucket/key`, with pathlib's arithmetic.

    Picklable (only the URL travels; a worker opens its own client). Every file question goes to
    the bucket's `ObjectStorage` (`storage_for`, opened once per process), key = the path after
    the bucket."""

    __slots__ = ("url",)

    def __init__(self, url: str | ObjectPath):
        text = str(url)
        scheme = scheme_of(text)
        if scheme is None:
            raise StorageError(f"{text}: not an object-store URL")
        rest = text.split("://", 1)[1]
        bucket, _, key = rest.partition("/")
        if not bucket:
            raise StorageError(f"{text}: names no bucket; write {scheme}://bucket/prefix")
        key = "/".join(p for p in key.split("/") if p and p != ".")
        self.url = f"{scheme}://{bucket}/{key}".rstrip("/")

    # ----------------------------------------------------------------- arithmetic
    @property
    def scheme(self) -> str:
        return self.url.split("://", 1)[0]

    @property
    def bucket(self) -> str:
        return self.url.split("://", 1)[1].partition("/")[0]

    @property
    def key(self) -> str:
        return self.url.split("://", 1)[1].partition("/")[2]

    def __truediv__(self, other) -> ObjectPath:
        other = str(other)
        if "://" in other or other.startswith("/"):
            raise StorageError(f"{self.url}: cannot join the absolute location {other!r}")
        return ObjectPath(f"{self.url}/{other}")

    def joinpath(self, *parts) -> ObjectPath:
        out = self
        for part in parts:
            out = out / part
        return out

    @property
    def name(self) -> str:
        return self.key.rpartition("/")[2]

    @property
    def stem(self) -> str:
        name = self.name
        return name[: name.rindex(".")] if "." in name[1:] else name

    @property
    def suffix(self) -> str:
        name = self.name
        return name[name.rindex(".") :] if "." in name[1:] else ""

    @property
    def parent(self) -> ObjectPath:
        if not self.key:
            return self
        return ObjectPath(self.url.rpartition("/")[0] if "/" in self.key else f"{self.scheme}://{self.bucket}")

    @property
    def parents(self) -> list[ObjectPath]:
        out, here = [], self
        while here.key:
            here = here.parent
            out.append(here)
        return out

    def with_name(self, name: str) -> ObjectPath:
        return self.parent / name

    def with_suffix(self, suffix: str) -> ObjectPath:
        return self.with_name(self.stem + suffix)

    def relative_to(self, other) -> str:
        """The '/'-separated key of this location under `other` (a str, as keys are)."""
        base = ObjectPath(other).url
        if self.url == base:
            return ""
        if not self.url.startswith(base + "/"):
            raise ValueError(f"{self.url} is not under {base}")
        return self.url[len(base) + 1 :]

    def __str__(self) -> str:
        return self.url

    def __repr__(self) -> str:
        return f"ObjectPath({self.url!r})"

    def __eq__(self, other) -> bool:
        return isinstance(other, ObjectPath) and other.url == self.url

    def __hash__(self) -> int:
        return hash(self.url)

    def __lt__(self, other) -> bool:
        return self.url < str(other)

    def __reduce__(self):
        return (ObjectPath, (self.url,))

    def resolve(self) -> ObjectPath:
        """Already absolute: a URL names the same object from every node."""
        return self

    absolute = resolve

    # ----------------------------------------------------------------- file questions
    @property
    def storage(self) -> ObjectStorage:
        return storage_for(f"{self.scheme}://{self.bucket}")  # type: ignore[return-value]

    def stat(self) -> Stamp:
        found = self.storage.stat(self.key)
        if found is None:
            raise MissingObject(f"{self.url}: not found")
        return found

    def is_file(self) -> bool:
        return self.storage.stat(self.key) is not None

    def is_dir(self) -> bool:
        """A 'folder' exists on an object store when some object lies under it (one request)."""
        return self.storage.any_under(self.key)

    def exists(self) -> bool:
        return self.is_file() or self.is_dir()

    def is_symlink(self) -> bool:
        return False

    def mkdir(self, parents: bool = False, exist_ok: bool = False) -> None:
        """Nothing to create: a prefix exists once an object is written under it."""

    def read_bytes(self) -> bytes:
        return self.storage.read(self.key)

    def read_text(self, encoding: str = "utf-8") -> str:
        return self.read_bytes().decode(encoding)

    def write_bytes(self, data: bytes) -> int:
        self.storage.put(self.key, bytes(data))
        return len(data)

    def write_text(self, text: str, encoding: str = "utf-8") -> int:
        return self.write_bytes(text.encode(encoding))

    def upload(self, local: str | os.PathLike) -> Stamp:
        """Put a file staged on local scratch here, whole (`Storage.put_file`)."""
        return self.storage.put_file(self.key, Path(local))

    def unlink(self, missing_ok: bool = False) -> None:
        if not missing_ok and not self.is_file():
            raise MissingObject(f"{self.url}: not found")
        self.storage.delete(self.key)

    def iterdir(self) -> list[ObjectPath]:
        """The objects and 'folders' directly under this location, sorted (one listing)."""
        files, folders = self.storage.list_dir(self.key)
        return sorted(self / n for n in [*files, *folders])

    def glob(self, pattern: str) -> list[ObjectPath]:
        """`fnmatch` per level, as `Path.glob` (no `**`): one level over `iterdir` (objects and
        folders), several (`*/result.json`) over one recursive listing (objects only)."""
        import fnmatch

        if "/" not in pattern:
            return [p for p in self.iterdir() if fnmatch.fnmatch(p.name, pattern)]
        parts = pattern.split("/")
        if "**" in parts:
            raise StorageError(f"{self.url}: ObjectPath.glob does not take '**' ({pattern!r})")
        found = []
        for rel in self.rglob_files():
            names = rel.split("/")
            if len(names) == len(parts) and all(fnmatch.fnmatch(n, q) for n, q in zip(names, parts)):
                found.append(self / rel)
        return sorted(found)

    def rglob_files(self) -> dict[str, Stamp]:
        """{key relative to here: stamp} of every object under this location (one listing)."""
        prefix = self.key
        return {k[len(prefix) + 1 :] if prefix else k: s for k, s in self.storage.list(prefix).items()}


Location = Path | ObjectPath  # a file or folder of a run tree: a local path or an object-store location


def location(value: str | os.PathLike | ObjectPath) -> Location:
    """A config value (a path or a URL), or a location, as a `Location`."""
    if isinstance(value, (ObjectPath, Path)):
        return value
    text = os.fspath(value)
    if scheme_of(text) is None:
        return Path(text[len("file://") :] if text.startswith("file://") else text)
    return ObjectPath(text)


def on_object_store(value) -> bool:
    """Whether a value names a location on an object store (an `ObjectPath` or a URL)."""
    return isinstance(value, ObjectPath) or (isinstance(value, (str, os.PathLike)) and is_object_url(value))


def zarr_location(loc: str | os.PathLike | ObjectPath, read_only: bool = False):
    """What `zarr.open_*` takes for a location: the path itself on disk (zarr's LocalStore, today's
    bytes), on an object store a zarr `ObjectStore` whose root is the location's key. Rooted there,
    as a LocalStore is rooted at its folder, because zarr writes the metadata of every parent group
    up to its store's root: a store at the bucket would put `zarr.json` files above the artifact.
    One client per (key, mode) and process."""
    loc = location(loc)
    if isinstance(loc, Path):
        return loc
    storage = loc.storage
    found = storage._zarr_stores.get((loc.key, read_only))
    if found is None:
        found = storage._zarr_stores[(loc.key, read_only)] = storage.zarr_store(loc.key, read_only=read_only)
    return found


def locate(loc: str | os.PathLike | ObjectPath) -> tuple[Storage, str]:
    """The (storage, key) of a file's location: on disk the folder holding it and its name, on an
    object store its bucket's storage (opened once per process) and its key. Every read and write
    of one file through the layer goes through this, whatever holds it."""
    loc = location(loc)
    if isinstance(loc, ObjectPath):
        return loc.storage, loc.key
    return LocalStorage(loc.parent), loc.name


def relative_key(loc: str | os.PathLike | ObjectPath, root: str | os.PathLike | ObjectPath) -> str:
    """The '/'-separated key of a location under `root` (`os.path.relpath` on disk)."""
    loc = location(loc)
    if isinstance(loc, ObjectPath):
        return loc.relative_to(location(root))
    return os.path.relpath(loc, root)


def file_sha256(loc: str | os.PathLike | ObjectPath) -> str:
    """SHA-256 of a file's bytes, wherever it lives (`Storage.sha256`: streamed from disk)."""
    storage, key = locate(loc)
    return storage.sha256(key)


def write_text(loc: str | os.PathLike | ObjectPath, text: str) -> None:
    """Write a small file whole or not at all, durably (`Storage.put`: on disk a temporary file
    fsynced and renamed in, the folder fsynced; on an object store one PUT to its key)."""
    storage, key = locate(loc)
    storage.put(key, text.encode())
