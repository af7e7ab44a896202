"""The predictions artifact: a `hands` table (DESIGN.md §4.1) per decoder and split.

```
predictions/<run name>/
  artifact.json      provenance: decoder checkpoint hash, features provenance, split
  hands.parquet      one row per predicted hand per frame (score = presence probability)
  items/<seg>.parquet, done/   per-segment parts while predict runs (merged at the end)
```
"""

SCHEMA = "predictions"
VERSION = 1
DIR = "predictions"
HANDS = "hands.parquet"
ITEMS_DIR = "items"
