"""decode's planning of rows: which segments of which sequence go to which rows and items.

The rows a segment lands on are part of the segment store's bytes (frames.zarr, the index), so
these tests pin the assignment exactly: k = 1 (runs of at most `max_segments_per_item` per item)
and k > 1 (one item per shard of k rows, short sequences of one grid grouped, rows aligned to k),
with the per-grid counters shared across the parts of a composed dataset.
"""

from __future__ import annotations

from types import SimpleNamespace

import pytest

import stages.decode as decode
from vidihand.sources.base import SequenceInfo

NUM_FRAMES = 5
DS = {"source": "fake", "segment": {"num_frames": NUM_FRAMES}, "preprocess": {"height": 32, "pad_multiple": 16}}
WIDE, NARROW = (64, 32), (32, 32)  # original sizes: two grids after resizing to 32 rows


def _info(name: str, segments: int, size=WIDE, problem: str = "") -> SequenceInfo:
    return SequenceInfo("fake", name, "train", segments * NUM_FRAMES + 2, size[0], size[1], 30.0, problem)


def _plan(monkeypatch, infos, shard: int, per_item: int, grids: dict | None = None):
    monkeypatch.setattr(decode, "build_source", lambda ds: SimpleNamespace(sequences=lambda: list(infos)))
    group = {"max_segments_per_item": per_item, "input_hash": "sample", "num_cpus": 1, "codec": None}
    settings = decode.DecodeSettings.from_config({"decode": dict(group, shard_segments=shard)})
    grids = {} if grids is None else grids
    items, _ = decode.DecodeStage()._plan_part(settings, DS, "/nowhere", grids, shard)
    return items, grids


def _shape(item) -> tuple:
    """(item id, grid, rows, [(sequence, first segment, rows) per member])."""
    p = item.payload
    members = [(m["info"]["sequence"], m["first_segment"], m["rows"]) for m in p.get("members", [])]
    return item.item_id, p["grid"], p["rows"], members or [(p["info"]["sequence"], p["first_segment"], p["rows"])]


def test_one_segment_per_shard_cuts_long_sequences_into_runs_of_max_segments_per_item(monkeypatch):
    infos = [_info("a", 5), _info("bad", 0, problem="a.mp4: unreadable"), _info("b", 3, NARROW), _info("c", 2)]
    items, grids = _plan(monkeypatch, infos, shard=1, per_item=2)
    assert [_shape(i) for i in items] == [
        ("fake/a:000000", "5x32x64", [0, 1], [("a", 0, [0, 1])]),
        ("fake/a:000010", "5x32x64", [2, 3], [("a", 2, [2, 3])]),
        ("fake/a:000020", "5x32x64", [4], [("a", 4, [4])]),
        ("fake/bad:000000", "", [], [("bad", 0, [])]),
        ("fake/b:000000", "5x32x32", [0, 1], [("b", 0, [0, 1])]),
        ("fake/b:000010", "5x32x32", [2], [("b", 2, [2])]),
        ("fake/c:000000", "5x32x64", [5, 6], [("c", 0, [5, 6])]),
    ]
    assert grids == {"5x32x64": 7, "5x32x32": 3}
    assert "members" not in items[0].payload


def test_k_segments_per_shard_groups_short_sequences_and_aligns_rows_to_shards(monkeypatch):
    infos = [
        _info("a", 1),
        _info("b", 2),
        _info("bad", 0, problem="bad.mp4: unreadable"),
        _info("c", 1),
        _info("d", 5),
        _info("e", 1, NARROW),
        _info("f", 1),
        _info("g", 1, problem="g.mp4: corrupt"),
    ]
    items, grids = _plan(monkeypatch, infos, shard=3, per_item=64)
    assert [_shape(i) for i in items] == [
        ("fake/bad:000000", "", [], [("bad", 0, [])]),  # a, b's shard is flushed when the next one starts
        ("fake/a:000000..b", "5x32x64", [0, 1, 2], [("a", 0, [0]), ("b", 0, [1, 2])]),
        ("fake/c:000000", "5x32x64", [3], [("c", 0, [3])]),  # d's first 3 do not fit beside it
        ("fake/d:000000", "5x32x64", [6, 7, 8], [("d", 0, [6, 7, 8])]),
        ("fake/d:000015", "5x32x64", [9, 10], [("d", 3, [9, 10])]),
        ("fake/e:000000", "5x32x32", [0], [("e", 0, [0])]),  # another grid: a shard of its own
        ("fake/g:000000", "", [], [("g", 0, [])]),
        ("fake/f:000000", "5x32x64", [12], [("f", 0, [12])]),
    ]
    assert grids == {"5x32x64": 15, "5x32x32": 3}  # every shard is k rows, even one holding fewer segments
    assert all("members" in i.payload for i in items if i.payload["grid"])


def test_a_too_short_sequence_is_an_item_naming_its_length(monkeypatch):
    infos = [SequenceInfo("fake", "tiny", "train", NUM_FRAMES - 1, 64, 32, 30.0, extra={"path": "tiny.mp4"})]
    items, grids = _plan(monkeypatch, infos, shard=1, per_item=4)
    assert [_shape(i) for i in items] == [("fake/tiny:000000", "", [], [("tiny", 0, [])])]
    assert "fewer than one segment of 5" in items[0].payload["info"]["problem"] and grids == {}


@pytest.mark.parametrize("shard", [1, 4])
def test_the_parts_of_a_composed_dataset_continue_the_shared_row_counters(monkeypatch, shard):
    grids = {"5x32x64": 8}
    items, grids = _plan(monkeypatch, [_info("a", 2), _info("b", 1)], shard=shard, per_item=64, grids=grids)
    rows = [i.payload["rows"] for i in items]
    if shard == 1:
        assert rows == [[8, 9], [10]] and grids == {"5x32x64": 11}
    else:
        assert rows == [[8, 9, 10]] and grids == {"5x32x64": 12}


def test_allocate_rows_is_pure_and_gives_rows_of_one_shard_per_item():
    from cache_schema.sharding import RowItem, SegmentRun, allocate_rows

    start = {"g": 4}
    items, after = allocate_rows([("g", 2), ("", 0), ("g", 2), ("h", 1)], shard=4, per_item=1, next_row=start)
    assert start == {"g": 4}  # the caller's counters are not touched
    assert items == [
        RowItem("", (SegmentRun(1, 0, ()),)),
        RowItem("g", (SegmentRun(0, 0, (4, 5)), SegmentRun(2, 0, (6, 7)))),
        RowItem("h", (SegmentRun(3, 0, (0,)),)),
    ]
    assert after == {"g": 8, "h": 4}


def test_a_decode_group_without_a_key_is_refused_naming_it():
    from pipeline.stage import PipelineError

    with pytest.raises(PipelineError, match=r"no decode.input_hash, decode.codec: conf/stages/decode.yaml sets them"):
        decode.DecodeSettings.from_config({"decode": {"max_segments_per_item": 4, "num_cpus": 1, "shard_segments": 1}})
