"""The predictions artifact: a `hands` table (docs/architecture.md §2.3) per decoder and split.

```
predictions/<run name>/
  artifact.json      provenance: decoder checkpoint hash, features provenance, split
  hands.parquet      one row per predicted hand per frame (score = presence probability)
  items/<seg>.parquet, done/   per-segment parts while predict runs (merged at the end)
```
"""

from __future__ import annotations

from pathlib import Path

from cache_schema.artifact import item_filename
from cache_schema.layout import PREDICTIONS, PREDICTIONS_DIR
from cache_schema.storage import location

SCHEMA = PREDICTIONS.name  # the artifact schema is cache_schema/layout.py's
VERSION = PREDICTIONS.version
DIR = PREDICTIONS_DIR
HANDS = "hands.parquet"
ITEMS_DIR = "items"


def item_path(root: str | Path, item_id: str) -> Path:
    """Where one segment's rows wait, under `items/`, until `hands.parquet` merges them."""
    return location(root) / ITEMS_DIR / (item_filename(item_id)[: -len(".json")] + ".parquet")
