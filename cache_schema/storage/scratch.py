"""Node-local scratch: a folder on this node's own disk, and how much one staged input may take.

Libraries that write or read only files (matplotlib, torch.save, safetensors, ffmpeg, rerun,
TensorBoard) work here for a location on an object store (storage/staging.py, and
`Storage.staged_folder`).
"""

from __future__ import annotations

import os
from pathlib import Path

from .errors import StorageError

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


def scratch_tag(loc) -> str:
    import hashlib

    return hashlib.sha256(str(loc).encode()).hexdigest()[:16]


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
