"""One storage layer for artifact bytes: a local folder, or a bucket of an object store.

An artifact root is either a plain path (`/data/vidihand/arctic`, the default, written exactly as
before) or a URL of an object store: `s3://bucket/prefix`, `gs://bucket/prefix`,
`az://container/prefix`. `open_storage(root)` returns a `Storage` for it; every key is a
'/'-separated path relative to that root, so an artifact tree names its files the same way on a
disk and in a bucket (provenance and records hold keys, never absolute locations).

The operations are the ones an artifact needs without rename or fsync:

- `read`, `read_range`, `stat`, `list`, `delete`;
- `put` / `put_file`: the object becomes visible whole or not at all (one PUT, or a completed
  multipart upload, to its final key; on disk a temporary file fsynced and renamed into place);
- `create`: create-if-absent (`ObjectExists` when the key is taken);
- `swap`: compare-and-swap against the `Stamp` the caller read (`VersionMismatch` otherwise).

A `Stamp` is (size, version): the version is the ETag (or the version id, where the store
keeps versions) on an object store and `st_mtime_ns` on disk. On disk every write through this
layer moves the file's mtime strictly forward, so a compare-and-swap never mistakes a newer file
written within one clock tick for the one the caller read.

Library: obstore (the Python binding of the Rust `object_store` crate). It speaks S3, GCS and
Azure behind one API, has the conditional puts this layer needs (`mode="create"` is
If-None-Match, an `UpdateVersion` is If-Match on the ETag), multipart uploads that are never
visible until completed, bounded retries with backoff, and reads credentials and the endpoint
from the standard environment variables (`AWS_ACCESS_KEY_ID`, `AWS_ENDPOINT_URL`,
`AWS_ALLOW_HTTP`, `GOOGLE_APPLICATION_CREDENTIALS`, `AZURE_STORAGE_ACCOUNT_NAME`, ...); zarr's
own `zarr.storage.ObjectStore` wraps the same object, so a zarr array on the store shares the
connection. `StorageOptions` overrides the environment; its values never leave this module
(`repr` and every message name only the URL).
"""

from __future__ import annotations

import errno
import json
import os
import re
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

OBJECT_SCHEMES = ("s3", "gs", "az")  # the URL schemes `open_storage` takes to an object store
_SCHEME_ALIASES = {"gcs": "gs", "abfs": "az", "azure": "az"}


# --------------------------------------------------------------------------- errors


class StorageError(RuntimeError):
    """A storage operation that failed; the message names the object (URL) and what to do."""


class MissingObject(StorageError, FileNotFoundError):
    pass


class ObjectExists(StorageError, FileExistsError):
    """`create` found the key taken."""


class VersionMismatch(StorageError):
    """`swap` found another version than the one the caller read."""


class MissingBucket(StorageError):
    pass


class AccessDenied(StorageError, PermissionError):
    pass


class Unreachable(StorageError, ConnectionError):
    """The endpoint did not answer within the retry budget (bounded retries with backoff)."""


# --------------------------------------------------------------------------- stamps and options


@dataclass(frozen=True)
class Stamp:
    """What identifies one version of an object: its size and its version string (ETag or
    version id on an object store, `st_mtime_ns` on disk)."""

    size: int
    version: str
    mtime_ns: int = field(default=0, compare=False)  # when it was written (whole seconds on S3), for ordering


@dataclass(frozen=True)
class StorageOptions:
    """Explicit settings that override the environment (`storage.client` in the config).

    `config` takes the store's own keys (obstore's S3Config / GCSConfig / AzureConfig: e.g.
    `endpoint`, `region`, `access_key_id`), `allow_http` permits a plain-http endpoint. Retries:
    at most `max_retries` per request, with exponential backoff, and never longer than
    `retry_timeout_s` in all; then the request fails with `Unreachable`.
    """

    config: dict = field(default_factory=dict)
    allow_http: bool | None = None
    max_retries: int = 4
    retry_timeout_s: float = 30.0
    connect_timeout_s: float = 5.0

    @classmethod
    def from_mapping(cls, values: dict | None) -> StorageOptions:
        values = dict(values or {})
        known = {"config", "allow_http", "max_retries", "retry_timeout_s", "connect_timeout_s"}
        unknown = sorted(set(values) - known)
        if unknown:
            raise StorageError(f"storage.client: unknown option(s) {unknown}; known: {sorted(known)}")
        return cls(
            config={str(k): str(v) for k, v in dict(values.get("config") or {}).items() if v is not None},
            allow_http=values.get("allow_http"),
            max_retries=int(values.get("max_retries", 4)),
            retry_timeout_s=float(values.get("retry_timeout_s", 30.0)),
            connect_timeout_s=float(values.get("connect_timeout_s", 5.0)),
        )

    def __repr__(self) -> str:  # never the configured values: they may hold a secret
        return f"StorageOptions(keys={sorted(self.config)}, allow_http={self.allow_http})"


def scheme_of(root: str | os.PathLike) -> str | None:
    """'s3', 'gs' or 'az' for an object-store URL, None for a local path."""
    text = _text(root)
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


def _text(root) -> str:
    """A root as text: an `ObjectPath`'s URL (it has no `__fspath__`, on purpose), a path's string."""
    return root.url if type(root).__name__ == "ObjectPath" else os.fspath(root)


def is_object_url(root: str | os.PathLike) -> bool:
    return scheme_of(root) is not None


def join_key(*parts: str) -> str:
    """Join key parts with '/', dropping empty ones and stray slashes."""
    return "/".join(p.strip("/") for p in parts if p and p.strip("/"))


OPTIONS_ENV = "VIDIHAND_STORAGE_OPTIONS"  # the driver's `storage.client`, as JSON, for its workers

_OPENED: dict[str, Storage] = {}
_OPTIONS: list[StorageOptions] = []


def configure(options: StorageOptions | dict | None) -> None:
    """Set this process's explicit storage options (`storage.client`) for `storage_for`. A mapping
    is also put in the environment (`VIDIHAND_STORAGE_OPTIONS`), so the Ray workers this process
    starts, or whose job it submits (the runtime forwards `VIDIHAND_*`), open stores the same way."""
    if not isinstance(options, StorageOptions):
        mapping = dict(options or {})
        options = StorageOptions.from_mapping(mapping)
        if options == StorageOptions():
            # the defaults: nothing to hand on. A job without variables of its own starts its Ray
            # workers without a runtime-env setup of their own (the runtime forwards VIDIHAND_*)
            os.environ.pop(OPTIONS_ENV, None)
        else:
            os.environ[OPTIONS_ENV] = json.dumps(mapping, sort_keys=True)
    if not _OPTIONS or options != _OPTIONS[0]:
        _OPTIONS[:] = [options]
        _OPENED.clear()


def _current_options() -> StorageOptions:
    """This process's options: set by `configure`, else a driver's from the environment, else none."""
    if not _OPTIONS:
        _OPTIONS.append(StorageOptions.from_mapping(json.loads(os.environ.get(OPTIONS_ENV) or "{}")))
    return _OPTIONS[0]


def storage_for(root: str | os.PathLike | Storage) -> Storage:
    """The `Storage` of an artifact root, an object store's client opened once per process."""
    if isinstance(root, Storage):
        return root
    if scheme_of(root) is None:
        return open_storage(root)
    url = _text(root).rstrip("/")
    found = _OPENED.get(url)
    if found is None:
        found = _OPENED[url] = ObjectStorage(url, _current_options())
    return found


def open_storage(root: str | os.PathLike, options: StorageOptions | dict | None = None) -> Storage:
    """The `Storage` of an artifact root: a local folder or an object-store prefix."""
    if not isinstance(options, StorageOptions):
        options = StorageOptions.from_mapping(options)
    if scheme_of(root) is None:
        text = os.fspath(root)
        return LocalStorage(Path(text[len("file://") :] if text.startswith("file://") else text))
    return ObjectStorage(_text(root), options)


# --------------------------------------------------------------------------- the interface


class Storage:
    """The operations on one root; keys are relative, '/'-separated."""

    url: str

    def describe(self, key: str = "") -> str:
        """The object's location for messages: `root/key` (never a credential)."""
        return f"{self.url.rstrip('/')}/{key}" if key else self.url

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.url!r})"

    def read(self, key: str) -> bytes:
        raise NotImplementedError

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
        raise NotImplementedError

    def put_file(self, key: str, local: Path) -> Stamp:
        """Upload a file staged on local scratch to `key`, visible whole or not at all."""
        raise NotImplementedError

    def create(self, key: str, data: bytes) -> Stamp:
        raise NotImplementedError

    def swap(self, key: str, data: bytes, expected: Stamp) -> Stamp:
        raise NotImplementedError

    def list(self, prefix: str = "") -> dict[str, Stamp]:
        """{key: stamp} of every object under `prefix` (recursively)."""
        raise NotImplementedError

    def delete(self, key: str) -> None:
        """Remove `key`; a missing key is not an error."""
        raise NotImplementedError

    def any_under(self, prefix: str) -> bool:
        """Whether some object lies under the folder `prefix` (one request on an object store)."""
        raise NotImplementedError

    def list_dir(self, prefix: str = "") -> tuple[list[str], list[str]]:
        """(names of the objects, names of the 'folders') directly under `prefix`, one level."""
        raise NotImplementedError

    def local_path(self, key: str = "") -> Path | None:
        """The file behind `key` on a local root (zarr, pyarrow and preadv read it in place);
        None on an object store."""
        return None

    def zarr_store(self, key: str = "", read_only: bool = False):
        """A zarr v3 store rooted at `key`."""
        raise NotImplementedError


# --------------------------------------------------------------------------- local folder


def fsync_dir(path: str | os.PathLike) -> None:
    """Make a directory entry (a file created or renamed into `path`) durable."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems do not fsync directories
        pass
    finally:
        os.close(fd)


class LocalStorage(Storage):
    """A folder on a POSIX file system: today's layout and bytes, durable by fsync and rename."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.url = str(self.root)
        self._guards = threading.Lock()

    def describe(self, key: str = "") -> str:
        return str(self.root / key) if key else str(self.root)

    def path(self, key: str) -> Path:
        return self.root / key if key else self.root

    def local_path(self, key: str = "") -> Path | None:
        return self.path(key)

    @staticmethod
    def _stamp(st: os.stat_result) -> Stamp:
        return Stamp(int(st.st_size), str(int(st.st_mtime_ns)), int(st.st_mtime_ns))

    def read(self, key: str) -> bytes:
        try:
            return self.path(key).read_bytes()
        except FileNotFoundError:
            raise MissingObject(f"{self.describe(key)}: not found") from None

    def read_stamped(self, key: str) -> tuple[bytes, Stamp]:
        try:
            with open(self.path(key), "rb") as fh:
                return fh.read(), self._stamp(os.fstat(fh.fileno()))
        except FileNotFoundError:
            raise MissingObject(f"{self.describe(key)}: not found") from None

    def read_range(self, key: str, start: int, length: int) -> bytes:
        try:
            fd = os.open(self.path(key), os.O_RDONLY)
        except FileNotFoundError:
            raise MissingObject(f"{self.describe(key)}: not found") from None
        try:
            return os.pread(fd, length, start)
        finally:
            os.close(fd)

    def stat(self, key: str) -> Stamp | None:
        try:
            return self._stamp(os.stat(self.path(key)))
        except FileNotFoundError:
            return None

    def modified(self, key: str) -> float | None:
        try:
            return os.stat(self.path(key)).st_mtime
        except FileNotFoundError:
            return None

    def _staged(self, key: str, data: bytes | None = None, source: Path | None = None) -> Path:
        """A temporary file beside `key` holding the new bytes, fsynced, its mtime after the
        current file's (see the module doc), not yet visible under `key`."""
        path = self.path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        # one temporary name per writer (pid, thread): a write interrupted before its rename leaves a
        # file that the same writer's next write of this key replaces, never a growing litter
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}.{threading.get_ident()}")
        with open(tmp, "wb") as fh:
            if source is None:
                fh.write(data)
            else:
                with open(source, "rb") as src:
                    while block := src.read(1 << 22):
                        fh.write(block)
            fh.flush()
            os.fsync(fh.fileno())
        try:
            before = os.stat(path).st_mtime_ns
        except FileNotFoundError:
            before = None
        if before is not None and os.stat(tmp).st_mtime_ns <= before:
            os.utime(tmp, ns=(before + 1, before + 1))
        return tmp

    def put(self, key: str, data: bytes) -> Stamp:
        tmp = self._staged(key, data)
        os.replace(tmp, self.path(key))
        fsync_dir(self.path(key).parent)
        return self._stamp(os.stat(self.path(key)))

    def put_file(self, key: str, local: Path) -> Stamp:
        local = Path(local)
        target = self.path(key)
        if local.parent.resolve() == target.parent.resolve() or _same_device(local, target.parent):
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(local, target)  # staged on the same file system: a rename, no copy
        else:
            os.replace(self._staged(key, source=local), target)
        fsync_dir(target.parent)
        return self._stamp(os.stat(target))

    def create(self, key: str, data: bytes) -> Stamp:
        tmp = self._staged(key, data)
        try:
            os.link(tmp, self.path(key))  # fails when the name exists: create-if-absent
        except FileExistsError:
            raise ObjectExists(f"{self.describe(key)}: already exists") from None
        finally:
            tmp.unlink(missing_ok=True)
        fsync_dir(self.path(key).parent)
        return self._stamp(os.stat(self.path(key)))

    def _guard(self, key: str):
        import fcntl  # POSIX only, like the rest of the pipeline

        path = self.path(key)
        guard_path = path.with_name(f".{path.name}.guard")

        class _Guard:
            def __enter__(guard):
                path.parent.mkdir(parents=True, exist_ok=True)
                guard.fd = os.open(guard_path, os.O_CREAT | os.O_RDWR, 0o644)
                fcntl.flock(guard.fd, fcntl.LOCK_EX)

            def __exit__(guard, *exc):
                fcntl.flock(guard.fd, fcntl.LOCK_UN)
                os.close(guard.fd)

        return _Guard()

    def swap(self, key: str, data: bytes, expected: Stamp) -> Stamp:
        with self._guard(key):  # every swap of this key decides under one flock
            now = self.stat(key)
            if now is None:
                raise MissingObject(f"{self.describe(key)}: gone before it could be replaced")
            if now != expected:
                raise VersionMismatch(f"{self.describe(key)}: changed since it was read")
            return self.put(key, data)

    def list(self, prefix: str = "") -> dict[str, Stamp]:
        base = self.path(prefix)
        out: dict[str, Stamp] = {}
        if base.is_file():
            st = base.stat()
            return {prefix: self._stamp(st)}
        for folder, dirs, files in os.walk(base):
            dirs.sort()
            rel = os.path.relpath(folder, self.root)
            for name in sorted(files):
                try:
                    st = os.stat(os.path.join(folder, name))
                except FileNotFoundError:
                    continue
                out[name if rel == "." else f"{rel}/{name}".replace(os.sep, "/")] = self._stamp(st)
        return out

    def delete(self, key: str) -> None:
        self.path(key).unlink(missing_ok=True)

    def any_under(self, prefix: str) -> bool:
        return self.path(prefix).is_dir()

    def list_dir(self, prefix: str = "") -> tuple[list[str], list[str]]:
        try:
            children = sorted(os.scandir(self.path(prefix)), key=lambda e: e.name)
        except (FileNotFoundError, NotADirectoryError):
            return [], []
        return [e.name for e in children if not e.is_dir()], [e.name for e in children if e.is_dir()]

    def zarr_store(self, key: str = "", read_only: bool = False):
        import zarr

        return zarr.storage.LocalStore(self.path(key), read_only=read_only)


def _same_device(a: Path, folder: Path) -> bool:
    try:
        while not folder.exists():
            folder = folder.parent
        return os.stat(a).st_dev == os.stat(folder).st_dev
    except OSError:
        return False


# --------------------------------------------------------------------------- object store


# Where each kind of store takes its endpoint, for the message of one that does not answer ("": a
# request URL named by a library's error, whose scheme is http(s)).
_ENDPOINT_HINT = {
    "s3": "AWS_ENDPOINT_URL / storage.client.config.endpoint",
    "az": "AZURE_STORAGE_ENDPOINT (AZURE_STORAGE_USE_EMULATOR for Azurite) / storage.client.config.endpoint",
    "gs": "GOOGLE_APPLICATION_CREDENTIALS / storage.client.config",
    "": "storage.client.config.endpoint (AWS_ENDPOINT_URL for S3)",
}


def classify_error(exc: Exception, where: str, doing: str, bucket: str, key: str = "") -> StorageError:
    """An obstore error as the layer's named error: `where` names the object, `doing` the
    operation ("read", "list", ...), `bucket` the `scheme://bucket` for a missing bucket."""
    from obstore import exceptions as ox

    text = str(exc)
    if isinstance(exc, ox.AlreadyExistsError):
        return ObjectExists(f"{where}: already exists")
    if isinstance(exc, ox.PreconditionError):
        return VersionMismatch(f"{where}: changed since it was read")
    # the status itself, never a bare "403": a request id or host id in the body may contain it
    denied = "403 Forbidden" in text.split("Debug")[0] or "status: 403" in text
    if isinstance(exc, (ox.PermissionDeniedError, ox.UnauthenticatedError)) or (
        denied and not isinstance(exc, ox.NotFoundError)
    ):
        return AccessDenied(
            f"{where}: access denied while trying to {doing}; check the credentials (AWS_ACCESS_KEY_ID / "
            "AWS_PROFILE, GOOGLE_APPLICATION_CREDENTIALS, AZURE_STORAGE_*) or storage.client.config"
        )
    if "NoSuchBucket" in text or "bucket does not exist" in text.lower():
        return MissingBucket(
            f"{bucket}: the bucket does not exist (while trying to {doing} {key or where}); "
            "create it or correct paths.root"
        )
    if isinstance(exc, (ox.NotFoundError, FileNotFoundError)):
        return MissingObject(f"{where}: not found")
    if any(s in text for s in ("error sending request", "Connection refused", "timed out", "dns error", "connect")):
        return Unreachable(
            f"{where}: the endpoint did not answer while trying to {doing} (retried with backoff); "
            f"check {_ENDPOINT_HINT.get(bucket.split('://', 1)[0], _ENDPOINT_HINT[''])} and the network"
        )
    return StorageError(f"{where}: {doing} failed: {type(exc).__name__}: {text.splitlines()[0][:300]}")


_REQUEST = re.compile(r"Error performing (\w+) (\S+?)(?: in [\d.]+\w*s)?(?:,| -|$)", re.MULTILINE)
_DOING = {"GET": "read", "HEAD": "stat", "PUT": "write", "POST": "write", "DELETE": "delete"}


def named_error(exc: BaseException) -> StorageError | None:
    """A storage failure raised below a library that holds its own client (zarr's `ObjectStore`
    reads and writes chunks through obstore directly) as the layer's named error, naming the
    request's URL; the error itself when it is one already; None for any other exception. A
    worker's item failure then says "access denied" or "the endpoint did not answer" in one line,
    not a page of obstore's debug output."""
    if isinstance(exc, StorageError):
        return exc
    try:
        from obstore import exceptions as ox
    except ImportError:  # pragma: no cover - obstore is a dependency
        return None
    if not isinstance(exc, ox.BaseError):
        return None
    found = _REQUEST.search(str(exc))
    method, url = (found.group(1), found.group(2)) if found else ("", "the store")
    return classify_error(exc, url, _DOING.get(method, "reach it"), url)


class ObjectStorage(Storage):
    """A prefix of a bucket (S3 or S3-compatible, GCS, Azure Blob) through obstore."""

    def __init__(self, url: str, options: StorageOptions | None = None):
        import obstore.store

        options = options or StorageOptions()
        scheme = scheme_of(url)
        rest = url.split("://", 1)[1]
        bucket, _, prefix = rest.partition("/")
        if not bucket:
            raise StorageError(f"{url}: names no bucket; write {scheme}://bucket/prefix")
        self.url = f"{scheme}://{bucket}/{prefix.strip('/')}".rstrip("/")
        self.scheme, self.bucket, self.prefix = scheme, bucket, prefix.strip("/")
        client: dict[str, Any] = {"connect_timeout": timedelta(seconds=options.connect_timeout_s)}
        allow_http = options.allow_http
        if allow_http is None and scheme == "s3":
            # obstore reads AWS_ALLOW_HTTP itself; an endpoint given only in the explicit options
            # inherits it the same way
            allow_http = os.environ.get("AWS_ALLOW_HTTP", "").lower() in ("1", "true", "yes")
        if allow_http:
            client["allow_http"] = True
        retry = {
            "max_retries": options.max_retries,
            "retry_timeout": timedelta(seconds=options.retry_timeout_s),
            "backoff": {"init_backoff": timedelta(milliseconds=100), "max_backoff": timedelta(seconds=5), "base": 2},
        }
        config = dict(options.config)
        if scheme == "s3" and "endpoint" not in config and "aws_endpoint" not in config:
            # AWS_ENDPOINT_URL, as boto3 reads it (obstore reads AWS_ENDPOINT and AWS_ENDPOINT_URL_S3)
            endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
            if endpoint:
                config["endpoint"] = endpoint
        kind = {"s3": obstore.store.S3Store, "gs": obstore.store.GCSStore, "az": obstore.store.AzureStore}[scheme]

        def make(prefix: str):
            return kind(bucket, prefix=prefix or None, config=config, client_options=client, retry_config=retry)

        try:
            self._store = make(self.prefix)
        except Exception as exc:  # a bad key in the explicit options, an unparsable endpoint
            raise StorageError(
                f"{self.url}: cannot configure the store ({type(exc).__name__}); check storage.client"
            ) from None
        self._make = make
        self._zarr_stores: dict = {}  # zarr ObjectStores over this client (`zarr_location`)
        self.requests = 0  # requests sent by this object (benchmarks and the scale bounds read it)

    def __getstate__(self):  # a Ray task rebuilds the client from the URL and the environment
        raise TypeError("ObjectStorage is not pickled; pass the root URL and open_storage() it in the task")

    # ----------------------------------------------------------------- errors

    def _error(self, exc: Exception, key: str, doing: str) -> StorageError:
        return classify_error(exc, self.describe(key), doing, f"{self.scheme}://{self.bucket}", key)

    def _call(self, key: str, doing: str, fn, *args, requests: int = 1, **kwargs):
        self.requests += requests
        try:
            return fn(*args, **kwargs)
        except StorageError:
            raise
        except Exception as exc:
            raise self._error(exc, key, doing) from None

    @staticmethod
    def _meta_stamp(meta) -> Stamp:
        modified = meta.get("last_modified")
        mtime_ns = int(modified.timestamp() * 1e9) if modified is not None else 0
        return Stamp(int(meta["size"]), str(meta.get("version") or meta.get("e_tag") or ""), mtime_ns)

    # ----------------------------------------------------------------- operations

    def read(self, key: str) -> bytes:
        return self.read_stamped(key)[0]

    def read_stamped(self, key: str) -> tuple[bytes, Stamp]:
        import obstore

        result = self._call(key, "read", obstore.get, self._store, key)
        data = self._call(key, "read", lambda: bytes(result.bytes()), requests=0)  # the body of the same GET
        return data, self._meta_stamp(result.meta)

    def read_range(self, key: str, start: int, length: int) -> bytes:
        import obstore

        if length <= 0:
            return b""
        return bytes(self._call(key, "read", obstore.get_range, self._store, key, start=start, length=length))

    def stat(self, key: str) -> Stamp | None:
        import obstore

        try:
            return self._meta_stamp(self._call(key, "stat", obstore.head, self._store, key))
        except MissingObject:
            return None

    def modified(self, key: str) -> float | None:
        import obstore

        try:
            meta = self._call(key, "stat", obstore.head, self._store, key)
        except MissingObject:
            return None
        return meta["last_modified"].timestamp()

    def _put(self, key: str, payload, mode, doing: str) -> Stamp:
        import obstore

        result = self._call(key, doing, obstore.put, self._store, key, payload, mode=mode)
        if result.get("e_tag") or result.get("version"):
            size = payload.stat().st_size if isinstance(payload, Path) else len(payload)
            return Stamp(int(size), str(result.get("version") or result.get("e_tag")), time.time_ns())
        return self.stat(key)  # a store that returns no ETag on put

    def put(self, key: str, data: bytes) -> Stamp:
        return self._put(key, bytes(data), "overwrite", "write")

    def put_file(self, key: str, local: Path) -> Stamp:
        # obstore switches to a multipart upload above its chunk size; the object appears only
        # when the upload completes, and an interrupted one is never visible under the key
        return self._put(key, Path(local), "overwrite", "upload")

    def create(self, key: str, data: bytes) -> Stamp:
        return self._put(key, bytes(data), "create", "create")

    def swap(self, key: str, data: bytes, expected: Stamp) -> Stamp:
        mode = {"e_tag": expected.version} if expected.version.startswith('"') else {"version": expected.version}
        try:
            return self._put(key, bytes(data), mode, "replace")
        except MissingObject:
            raise MissingObject(f"{self.describe(key)}: gone before it could be replaced") from None

    def list(self, prefix: str = "") -> dict[str, Stamp]:
        import obstore

        out: dict[str, Stamp] = {}
        stream = self._call(prefix, "list", obstore.list, self._store, prefix or None, chunk_size=1000, requests=0)
        for batch in _guarded(stream, self, prefix):
            for meta in batch:
                out[meta["path"]] = self._meta_stamp(meta)
        return out

    def delete(self, key: str) -> None:
        import obstore

        try:
            self._call(key, "delete", obstore.delete, self._store, key)
        except MissingObject:
            pass

    def any_under(self, prefix: str) -> bool:
        import obstore

        prefix = prefix.strip("/")
        stream = self._call(
            prefix, "list", obstore.list, self._store, (prefix + "/") if prefix else None, chunk_size=1, requests=0
        )
        for batch in _guarded(stream, self, prefix):
            if batch:
                return True
        return False

    def list_dir(self, prefix: str = "") -> tuple[list[str], list[str]]:
        import obstore

        prefix = prefix.strip("/")
        found = self._call(prefix, "list", obstore.list_with_delimiter, self._store, prefix or None)
        files = sorted(m["path"].rpartition("/")[2] for m in found["objects"])
        folders = sorted(p.rstrip("/").rpartition("/")[2] for p in found["common_prefixes"])
        return files, folders

    def check(self) -> None:
        """One request that tells a missing bucket, denied access and an unreachable endpoint
        apart before a stage plans any work."""
        import obstore

        stream = self._call("", "list", obstore.list, self._store, None, chunk_size=1, requests=0)
        for _ in _guarded(stream, self, ""):
            break

    def zarr_store(self, key: str = "", read_only: bool = False):
        import zarr

        store = self._make(join_key(self.prefix, key)) if key else self._store
        return zarr.storage.ObjectStore(store, read_only=read_only)


def _guarded(stream, storage: ObjectStorage, prefix: str) -> Iterator:
    """Iterate a listing stream (one request per page of up to 1000 keys), naming its errors."""
    pages = 0
    while True:
        try:
            batch = next(stream)
        except StopIteration:
            storage.requests += max(pages, 1)  # an empty listing is one request too
            return
        except Exception as exc:
            raise storage._error(exc, prefix, "list") from None
        pages += 1
        yield batch


def is_disk_full(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


# --------------------------------------------------------------------------- locations
#
# Why a path type rather than (storage, key) pairs everywhere: the stages and data classes join,
# name and compare locations (`layout.features / "index.parquet"`, `.name`, `.parent`) far more
# often than they read or write one. On a local root a location stays a `pathlib.Path`, so the code
# that serves a disk is the code of before (same calls, same bytes); on an object store it is an
# `ObjectPath`, which joins and names like a `PurePosixPath` and answers the few file questions
# stages ask (exists, read/write whole, unlink, iterdir) through this layer. It deliberately has no
# `__fspath__`: a library handed an `ObjectPath` where it wants a file fails loudly instead of
# writing a folder named "s3:" — such call sites branch on `local_file()` or use the helpers below.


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


def version_token(stamp: Stamp) -> int:
    """The int a completion record stores as a data file's 'mtime': `st_mtime_ns` on disk, a
    63-bit hash of the ETag (or version id) on an object store, so a record's stamp is size + ETag
    there, as docs/architecture.md §2.5 says, without changing the record's format."""
    if stamp.version.isdigit() and int(stamp.version) == stamp.mtime_ns:
        return int(stamp.mtime_ns)
    import hashlib

    return int.from_bytes(hashlib.sha256(stamp.version.encode()).digest()[:8], "little") & (2**63 - 1)


# --------------------------------------------------------------------------- node-local staging
#
# Libraries that write or read only files (matplotlib, torch.save, safetensors, ffmpeg, rerun,
# TensorBoard) work on node-local scratch; a location on an object store is filled from there and
# uploaded from there. On a local root both helpers hand back the location itself, so nothing
# changes on a disk.

SCRATCH_ENV = "VIDIHAND_SCRATCH"  # a folder on the node's own disk (default: the system's temp folder)


def scratch_root() -> Path:
    """Node-local scratch: `$VIDIHAND_SCRATCH`, else `<tmp>/vidihand-scratch`. Bounded by what one
    run stages at once: the files of one output folder, one input, one shard per writer.

    Read from the environment because library code has no config: the pipeline turns
    `storage.scratch_dir`, when set, into this variable for the driver and every Ray worker
    (pipeline/settings.py `storage_env`); when null, each node's own variable holds."""
    import tempfile

    base = Path(os.environ.get(SCRATCH_ENV) or os.path.join(tempfile.gettempdir(), "vidihand-scratch"))
    base.mkdir(parents=True, exist_ok=True)
    return base


def _tag(loc) -> str:
    import hashlib

    return hashlib.sha256(str(loc).encode()).hexdigest()[:16]


class staged_output:
    """`with staged_output(loc) as folder:` write files into `folder`; on a clean exit they are on
    `loc`. A local `loc` is the folder itself. On an object store `folder` is fresh node-local
    scratch, and on exit every file is uploaded whole (`put_file`), the names in `last` after all
    the others (a reader that checks for them sees the rest complete), then the scratch goes.
    Objects under the `replace` prefixes of `loc` that this run did not write are deleted (a set of
    panels redrawn with other names). An exception uploads nothing."""

    def __init__(self, loc, last: tuple[str, ...] = (), replace: tuple[str, ...] = ()):
        self.loc, self.last, self.replace = location(loc), tuple(last), tuple(replace)
        self.folder: Path | None = None

    def __enter__(self) -> Path:
        if isinstance(self.loc, Path):
            return self.loc
        import tempfile

        self.folder = Path(tempfile.mkdtemp(prefix=f"out-{_tag(self.loc)}-", dir=scratch_root()))
        return self.folder

    def __exit__(self, kind, exc, tb) -> None:
        if self.folder is None:
            return
        import shutil

        try:
            if kind is None:
                upload_tree(self.folder, self.loc, last=self.last, replace=self.replace)
        finally:
            shutil.rmtree(self.folder, ignore_errors=True)


def upload_tree(folder: Path, loc, last: tuple[str, ...] = (), replace: tuple[str, ...] = ()) -> list[str]:
    """Upload every file under the local `folder` to `loc` (keys relative to it); `last` go last."""
    loc = location(loc)
    files = sorted(str(p.relative_to(folder)).replace(os.sep, "/") for p in Path(folder).rglob("*") if p.is_file())
    order = sorted(files, key=lambda rel: (rel in last, last.index(rel) if rel in last else 0, rel))
    for rel in order:
        (loc / rel).upload(Path(folder) / rel)
    for prefix in replace:
        for rel in (loc / prefix).rglob_files():
            key = f"{prefix.strip('/')}/{rel}"
            if key not in files:
                (loc / key).unlink(missing_ok=True)
    return files


STAGE_LIMIT_ENV = "VIDIHAND_STAGE_LIMIT_GB"  # the most one staged input may take on scratch (default 50)
STAGE_LIMIT_DEFAULT_GB = 50


def stage_limit_bytes() -> int:
    """What one staged input may take on scratch: `$VIDIHAND_STAGE_LIMIT_GB` (the pipeline sets it
    from `storage.stage_limit_gb` when that is given, as for `scratch_root`), else 50 GB."""
    text = os.environ.get(STAGE_LIMIT_ENV) or str(STAGE_LIMIT_DEFAULT_GB)
    try:
        gigabytes = float(text)
    except ValueError:
        gigabytes = float("nan")
    if not gigabytes > 0 or gigabytes == float("inf"):  # nan fails the comparison too
        raise StorageError(f"{STAGE_LIMIT_ENV}={text!r}: must be a positive number of GB (storage.stage_limit_gb)")
    return int(gigabytes * 1e9)


def stage_input(loc, limit_bytes: int | None = None) -> Path:
    """A node-local copy of an input on an object store (a file, or every object under a folder),
    fetched once per node and kept while the objects keep their size and ETag; a local `loc` is
    returned as it is. `limit_bytes` bounds what one input may stage (a clear error beyond it,
    naming the input). Two processes staging one input each write their own temporary copy and
    rename it in: either's is whole."""
    import json as _json
    import shutil
    import tempfile

    loc = location(loc)
    if isinstance(loc, Path):
        return loc
    if limit_bytes is None:
        limit_bytes = stage_limit_bytes()
    storage = loc.storage
    single = storage.stat(loc.key)
    listing = {"": single} if single is not None else loc.rglob_files()
    if not listing:
        raise MissingObject(f"{loc}: not found (no object, and no objects under it)")
    total = sum(s.size for s in listing.values())
    if limit_bytes is not None and total > limit_bytes:
        raise StorageError(
            f"{loc}: {total / 1e9:.2f} GB is more than the {limit_bytes / 1e9:.2f} GB a staged input may take "
            f"on node-local scratch ({scratch_root()}); raise storage.stage_limit_gb ({STAGE_LIMIT_ENV}) on a "
            f"larger disk (storage.scratch_dir, {SCRATCH_ENV}), or put the input on a disk every node mounts"
        )
    name = loc.name or loc.bucket
    target = scratch_root() / "inputs" / _tag(loc) / name
    stamp_file = target.parent / ".stamps.json"
    wanted = {k: [s.size, s.version] for k, s in sorted(listing.items())}
    try:
        if _json.loads(stamp_file.read_text()) == wanted and target.exists():
            return target
    except (OSError, ValueError):
        pass
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".staging-", dir=target.parent))
    try:
        data = tmp / name
        for rel, st in listing.items():
            dest = data / rel if rel else data
            dest.parent.mkdir(parents=True, exist_ok=True)
            dest.write_bytes(storage.read(f"{loc.key}/{rel}".strip("/") if rel else loc.key))
            if st.mtime_ns:  # the object's time: what an input's identity (size, mtime) then sees
                os.utime(dest, ns=(st.mtime_ns, st.mtime_ns))
        if target.exists():
            shutil.rmtree(target) if target.is_dir() else target.unlink()
        os.replace(data, target)
        (tmp / "stamps").write_text(_json.dumps(wanted))
        os.replace(tmp / "stamps", stamp_file)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target
