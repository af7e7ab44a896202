"""The storage layer's named errors: each message names the object (its URL or path) and what to do.

`classify_error` turns an obstore error into one of them; `named_error` does the same for an
error raised below a library that holds its own client (zarr's `ObjectStore`).
"""

from __future__ import annotations

import errno
import re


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


def is_disk_full(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


class LeaseHeld(RuntimeError):
    """`Storage.lock`: another run holds the writer lock; the message names it."""


class LeaseLost(RuntimeError):
    """`Storage.lock`: this run's writer lock was taken over: it must stop writing."""
