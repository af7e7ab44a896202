"""The overlay targets' completion records (`targets/done/`, written by `render`): which kinds each
segment got.

`render` records one entry per segment whose `info` is `{"kinds": [...]}`: the overlay kinds it
drew for that segment (a segment whose labels are joints only gets a skeleton and no mesh).
`render`'s finalize (the per-kind indexes) and `encode` with `encode.targets=store` (which
latents to make) both read it through `drawn_kinds`, so neither parses another stage's records
by hand.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.json as pajson

from cache_schema import records


def drawn_kinds(index: records.CompletionIndex, item_ids: list[str]) -> dict[str, pa.Array]:
    """{kind: the ids among `item_ids` whose completion record says that kind was drawn}, from one
    Arrow pass over the completion index's `info` column (one JSON parse of all of them, no
    per-item record lookup: at 1 M segments a per-item parse dominated finalize)."""
    ids = pa.array(item_ids, pa.string())
    rows = index.positions(ids)
    keep = np.flatnonzero(rows >= 0)
    if not len(keep):
        return {}
    ids = ids.take(pa.array(keep))
    info = index.table.column("info").combine_chunks().take(pa.array(rows[keep]))
    # One newline-delimited JSON buffer of every info (json.dumps escapes newlines inside strings).
    lines = pc.binary_join_element_wise(
        info.cast(pa.large_string()), pa.scalar("", pa.large_string()), pa.scalar("\n", pa.large_string())
    )
    parsed = pajson.read_json(
        pa.BufferReader(_utf8_data(lines)),
        parse_options=pajson.ParseOptions(
            explicit_schema=pa.schema([("kinds", pa.list_(pa.string()))]), unexpected_field_behavior="ignore"
        ),
    )
    kinds = parsed.column("kinds").combine_chunks()
    if len(kinds) != len(ids):
        raise RuntimeError(f"{index.root}: completion index info column parsed into {len(kinds)} rows, not {len(ids)}")
    flat = pc.list_flatten(kinds)
    owner = pc.list_parent_indices(kinds)
    return {kind: ids.take(owner.filter(pc.equal(flat, kind))) for kind in pc.unique(flat).to_pylist()}


def _utf8_data(strings: pa.Array) -> pa.Buffer:
    """The concatenated bytes of a large_string array without nulls (its data buffer, as sliced)."""
    offsets = np.frombuffer(strings.buffers()[1], dtype=np.int64)[strings.offset : strings.offset + len(strings) + 1]
    return strings.buffers()[2].slice(int(offsets[0]), int(offsets[-1] - offsets[0]))
