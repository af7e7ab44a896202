"""The errors every artifact module raises, and the hash every one of them computes.

At the bottom of `cache_schema/`'s import order (docs/architecture.md §4): storage, then tables,
records, artifact, integrity, then the stores (segments, latents, features, shards). A module
imports only from modules below it.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any


class ArtifactError(RuntimeError):
    """An artifact that cannot be used as asked (wrong schema, other provenance, locked)."""


class ChangedTable(ArtifactError):
    """A merged table whose bytes are not the ones its stage recorded."""


def stable_hash(value: Any) -> str:
    """SHA-256 of a JSON-able value with sorted keys: the same on every machine and process."""
    blob = json.dumps(value, sort_keys=True, separators=(",", ":"), default=str).encode()
    return hashlib.sha256(blob).hexdigest()
