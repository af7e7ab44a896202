"""A prefix of a bucket (S3 or S3-compatible, GCS, Azure Blob) through obstore, the client
options that configure it, and the cache of opened stores (`storage_for`: one client per root
and process).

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

import json
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

from .base import Stamp, Storage, join_key, root_text, scheme_of
from .errors import MissingObject, StorageError, classify_error
from .lease import Lease
from .local import LocalStorage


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
    url = root_text(root).rstrip("/")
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
    return ObjectStorage(root_text(root), options)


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
        if allow_http is None and scheme == "az":
            allow_http = _azure_emulator()  # Azurite listens on plain http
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
        if scheme == "az" and _azure_emulator() and not os.environ.get("AZURE_STORAGE_ACCOUNT_NAME"):
            if not {"account_name", "azure_storage_account_name"} & set(config):
                # the emulator's one account, named: obstore's AzureStore cannot name itself
                # without it (its repr panics, and zarr puts that repr in its messages)
                config["account_name"] = "devstoreaccount1"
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
        version = meta.get("version")
        if not version:
            # an ETag as the HTTP header gives it, quoted: Azure's listing (and GCS's JSON listing)
            # gives the bare value, its HEAD and PUT the quoted one, and a listed stamp must equal
            # the stat of the same version (records compare them; a swap sends it as If-Match)
            etag = str(meta.get("e_tag") or "")
            version = etag if not etag or etag.startswith(('"', 'W/"')) else f'"{etag}"'
        return Stamp(int(meta["size"]), str(version), mtime_ns)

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

    def lock(self, prefix: str = "", heartbeat_s: float = 10.0, stale_after_s: float = 120.0) -> Lease:
        """A lease (storage/lease.py): an object store has no flock and no process ids of other hosts."""
        return Lease(self, prefix, heartbeat_s, stale_after_s)

    def zarr_store(self, key: str = "", read_only: bool = False):
        import zarr

        store = self._make(join_key(self.prefix, key)) if key else self._store
        return zarr.storage.ObjectStore(store, read_only=read_only)


def _azure_emulator() -> bool:
    """Whether obstore's Azure client is in emulator mode (Azurite: `AZURE_STORAGE_USE_EMULATOR`)."""
    return os.environ.get("AZURE_STORAGE_USE_EMULATOR", "").lower() in ("1", "true", "yes")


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
