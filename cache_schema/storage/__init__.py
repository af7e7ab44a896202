"""One storage layer for artifact bytes: a local folder, a bucket of an object store, or memory.

An artifact root is either a plain path (`/data/vidihand/arctic`, the default, written exactly as
before) or a URL of an object store: `s3://bucket/prefix`, `gs://bucket/prefix`,
`az://container/prefix`. `open_storage(root)` returns a `Storage` for it; every key is a
'/'-separated path relative to that root, so an artifact tree names its files the same way on a
disk and in a bucket (provenance and records hold keys, never absolute locations).

The model is zarr-python's: one abstract store, implementations behind it, and callers that
never ask which one they hold.

```
base.py     Storage (the contract) and Stamp (size + version: the ETag, or st_mtime_ns on disk)
errors.py   the named errors (missing object, denied, unreachable, ...) and how obstore's map to them
local.py    LocalStorage: fsync and rename, the flock guard, the writer lock as a file (FileLock)
object.py   ObjectStorage (obstore: S3, GCS, Azure), its client options, one client per root
lease.py    the writer lock as a lease, on any storage with create-if-absent and compare-and-swap
memory.py   MemoryStorage: in-process, an object store's semantics, for unit tests
path.py     ObjectPath (pathlib's arithmetic for a URL), location(), locate() -> (storage, key)
scratch.py  node-local scratch: where it is, how much one staged input may take
staging.py  staged outputs and inputs through scratch, for libraries that want files
inputs.py   inputs read item by item: one file fetched for one read, a folder kept per node by ETag
```

The primitives every implementation provides: `read`, `read_range`, `stat`, `list`, `delete`;
`put` (visible whole or not at all), `create` (create-if-absent, `ObjectExists`), `swap`
(compare-and-swap against the `Stamp` the caller read, `VersionMismatch`). On top of them, the
operations that differ by medium are methods too — `lock` (a flock-decided file on disk, a lease
elsewhere), `atomic_write`, `stamp`/`stamps`, `clear`, `flush`, `read_with`, `staged_folder`, `sha256` — so that
no code outside this package asks whether a root is local (tests/test_storage_contract.py holds
the three implementations to one behaviour).

Why the package keeps the name `storage` rather than `artifacts`: it knows nothing of artifacts
(no `artifact.json`, no records, no schemas: those are cache_schema/artifact.py and
cache_schema/records.py, one level up); it is where bytes live and how they are written whole,
locked and listed. `cache_schema.artifact` is the artifact. The names below are its public API.
"""

from .base import OBJECT_SCHEMES, RangeReader, Stamp, Storage, is_object_url, join_key, scheme_of, version_token
from .errors import (
    AccessDenied,
    LeaseHeld,
    LeaseLost,
    MissingBucket,
    MissingObject,
    ObjectExists,
    StorageError,
    Unreachable,
    VersionMismatch,
    classify_error,
    is_disk_full,
    named_error,
)
from .inputs import RangeFile, fetched, forget_blocks, object_sha256, open_input, read_input, stage_tree, tree_sha256
from .lease import Lease
from .local import CLEAR_TRASH_PREFIX, LOCK_FILE, FileLock, FileReader, LocalStorage, flock, fsync_dir
from .memory import MemoryStorage
from .object import OPTIONS_ENV, ObjectStorage, StorageOptions, configure, open_storage, storage_for
from .path import (
    Location,
    ObjectPath,
    file_sha256,
    locate,
    location,
    on_object_store,
    relative_key,
    write_text,
    zarr_location,
)
from .scratch import SCRATCH_ENV, STAGE_LIMIT_DEFAULT_GB, STAGE_LIMIT_ENV, scratch_root, stage_limit_bytes
from .staging import stage_input, staged_output, upload_tree

__all__ = [
    "OBJECT_SCHEMES",
    "OPTIONS_ENV",
    "RangeFile",
    "CLEAR_TRASH_PREFIX",
    "LOCK_FILE",
    "SCRATCH_ENV",
    "STAGE_LIMIT_DEFAULT_GB",
    "STAGE_LIMIT_ENV",
    "AccessDenied",
    "FileLock",
    "FileReader",
    "Lease",
    "LeaseHeld",
    "LeaseLost",
    "LocalStorage",
    "Location",
    "MemoryStorage",
    "MissingBucket",
    "MissingObject",
    "ObjectExists",
    "ObjectPath",
    "ObjectStorage",
    "RangeReader",
    "Stamp",
    "Storage",
    "StorageError",
    "StorageOptions",
    "Unreachable",
    "VersionMismatch",
    "classify_error",
    "configure",
    "file_sha256",
    "fetched",
    "flock",
    "forget_blocks",
    "fsync_dir",
    "is_disk_full",
    "is_object_url",
    "join_key",
    "locate",
    "location",
    "named_error",
    "on_object_store",
    "object_sha256",
    "open_input",
    "open_storage",
    "read_input",
    "relative_key",
    "scheme_of",
    "scratch_root",
    "stage_input",
    "stage_limit_bytes",
    "stage_tree",
    "staged_output",
    "storage_for",
    "tree_sha256",
    "upload_tree",
    "version_token",
    "write_text",
    "zarr_location",
]
