"""The data files of a run tree on an object store (moto's S3 server on 127.0.0.1): the segment
store, the latent cache and the feature cache (zarr through the store, the streamed feature shards
staged locally and uploaded whole, ranged reads), Parquet tables and their recorded stamps. Each is
written the same way on a local folder and under an `s3://` prefix, and the two trees must hold
the same files with the same bytes: an object store changes where bytes go, never what they are."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
import zarr
from helpers import cameras

from cache_schema import artifact as art
from cache_schema import features as feat
from cache_schema import integrity, records, tables
from cache_schema.latents import CONTROL, LatentCache
from cache_schema.segments import SegmentStore
from cache_schema.sharding import PARTIAL_DIR, scratch_dir
from cache_schema.shards import ShardReader
from cache_schema.storage import ObjectPath, location, storage_for


@pytest.fixture
def bucket_root(s3_bucket) -> ObjectPath:
    return location(f"s3://{s3_bucket}/runs/demo")


def tree(root) -> dict[str, bytes]:
    """{key: bytes} of every data file under `root`, on either storage (local bookkeeping that an
    object store has no use for, the flock guards and `.partial/`, left out)."""
    store = storage_for(root)
    return {
        k: store.read(k)
        for k in store.list()
        if not k.endswith(".guard") and not k.startswith(f"{PARTIAL_DIR}/") and "/." not in f"/{k}"
    }


def frames(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (5, 16, 24, 3), dtype=np.uint8)


def camera_rows(ids):
    return cameras(ids, width=24, height=16, fx=20.0, split="train")


def build_segments(root) -> SegmentStore:
    store = SegmentStore(root)
    store.create_arrays({"5x16x24": 4}, shard_segments=2)
    store.write_segments("5x16x24", {0: frames(0), 1: frames(1)})
    store.write_segments("5x16x24", {2: np.zeros((5, 16, 24, 3), np.uint8)})  # all fill value: still a file
    for stem, ids, rows in (("a", ["d/s/000000", "d/s/000005"], [0, 1]), ("b", ["d/s/000010"], [2])):
        index = pa.table({"segment_id": ids, "grid": ["5x16x24"] * len(ids), "row": rows})
        store.write_item_tables(stem, camera_rows(ids), tables.empty_hands_table(), index)
    store.finalize(["a", "b"])
    return store


def test_the_segment_store_on_the_bucket_holds_the_bytes_of_a_local_one(tmp_path, bucket_root):
    local = build_segments(tmp_path / "segments")
    remote = build_segments(bucket_root / "segments")
    assert tree(remote.root) == tree(local.root)
    assert sorted(tree(remote.root)) == [
        "cameras.parquet",
        "frames.zarr/5x16x24/c/0/0/0/0/0",
        "frames.zarr/5x16x24/c/1/0/0/0/0",
        "frames.zarr/5x16x24/zarr.json",
        "frames.zarr/zarr.json",
        "hands.parquet",
        "index.parquet",
        *[f"items/{s}/{t}.parquet" for s in "ab" for t in ("cameras", "hands", "index")],
    ]
    np.testing.assert_array_equal(remote.read_segment("5x16x24", 1), frames(1))
    np.testing.assert_array_equal(remote.read_segment("5x16x24", 2), np.zeros((5, 16, 24, 3), np.uint8))
    assert remote.index() == local.index() and remote.camera("d/s/000005") == local.camera("d/s/000005")
    with pytest.raises(integrity.MissingShard, match=r"s3://.*/segments/frames.zarr/5x16x24/c/1/0/0/0/0.*missing"):
        storage_for(remote.root).delete("frames.zarr/5x16x24/c/1/0/0/0/0")
        remote.read_segment("5x16x24", 3)  # a lost shard is an error naming the object, never zeros
    stamps = remote.stamps("5x16x24", [0, 1], "a")
    assert [s[0] for s in stamps] == ["frames.zarr/5x16x24/c/0/0/0/0/0"] + [
        f"items/a/{t}.parquet" for t in ("cameras", "hands", "index")
    ]


def test_latents_on_the_bucket_hold_the_bytes_of_local_ones(tmp_path, bucket_root):
    def build(root):
        cache = LatentCache(root)
        cache.create_arrays({"2x2x3": 4}, ["skeleton"], "bfloat16", shard_segments=2)
        value = np.random.default_rng(3).standard_normal((16, 2, 2, 3)).astype(np.float32)
        cache.write_rows("2x2x3", CONTROL, {0: value, 1: -value})
        cache.write("2x2x3", "inactive", 0, np.zeros((16, 2, 2, 3), np.float32))
        return cache, value

    local, value = build(tmp_path / "latents")
    remote, _ = build(bucket_root / "latents")
    assert tree(remote.root) == tree(local.root)
    np.testing.assert_array_equal(remote.read("2x2x3", CONTROL, 1), local.read("2x2x3", CONTROL, 1))
    assert remote.read_context("2x2x3", 0).shape == (96, 2, 2, 3)
    with pytest.raises(integrity.MissingShard, match="missing"):
        remote.read("2x2x3", CONTROL, 3)


GRID, C = "3x2x4", 8


def activation(row: int) -> np.ndarray:
    return np.random.default_rng(row).standard_normal((C, 3, 2, 4)).astype(np.float16)


def build_features(root, codec="none") -> feat.FeatureCache:
    cache = feat.FeatureCache(root)
    cache.create_arrays({GRID: 6}, ["L1_s0"], C, "float16", codec, shard_segments=4)
    for shard, rows in ((0, [0, 1, 2, 3]), (1, [4, 5])):
        writer = cache.writer(GRID, "L1_s0", shard)
        for row in rows:
            writer.add_row(row, activation(row).transpose(1, 0, 2, 3))
        writer.commit()
    cache.write_index(
        pa.table(
            {
                "segment_id": [f"d/s/{i:06d}" for i in range(6)],
                "grid": [GRID] * 6,
                "row": list(range(6)),
                "split": ["train"] * 6,
                "num_frames": [9] * 6,
            }
        )
    )
    return cache


@pytest.mark.parametrize("codec", ["none", "zstd"])
def test_feature_shards_on_the_bucket_are_the_local_bytes_and_read_by_ranges(tmp_path, bucket_root, codec):
    local = build_features(tmp_path / "features", codec)
    remote = build_features(bucket_root / "features", codec)
    assert tree(remote.root) == tree(local.root)
    reader = ShardReader(remote, GRID, "L1_s0")
    array = zarr.open_array(tmp_path / "features" / feat.FEATURES / GRID / "L1_s0", mode="r")
    store = storage_for(f"s3://{bucket_root.bucket}")
    for row in range(6):
        out = np.empty((3, C, 2, 4), np.float16)
        before = store.requests
        reader.read_into(row, out)
        np.testing.assert_array_equal(out.transpose(1, 0, 2, 3), activation(row))
        np.testing.assert_array_equal(out.transpose(1, 0, 2, 3), np.asarray(array[row]))
        if codec == "none" and row not in (0, 4):  # the shard's index is known: one HEAD + one ranged GET
            assert store.requests - before == 2
    # a rewrite of one row keeps the shard's other rows, read back from the object by ranges
    remote.write(GRID, "L1_s0", 5, -activation(5))
    np.testing.assert_array_equal(remote.read(GRID, "L1_s0", 5), -activation(5))
    np.testing.assert_array_equal(remote.read(GRID, "L1_s0", 4), activation(4))
    assert remote.index().num_rows == 6 and remote.taps() == ["L1_s0"]


def test_a_shard_is_invisible_under_its_key_until_its_upload_and_an_abort_leaves_nothing(tmp_path, bucket_root):
    cache = feat.FeatureCache(bucket_root / "features")
    cache.create_arrays({GRID: 6}, ["L1_s0"], C, "float16", shard_segments=4)
    final = cache.shard_path(GRID, "L1_s0", 0)
    writer = cache.writer(GRID, "L1_s0", 0)
    assert writer.tmp.parent == scratch_dir(cache.root) and not str(writer.tmp).startswith("s3:")
    for row in range(3):
        writer.add_row(row, activation(row).transpose(1, 0, 2, 3))
        assert not final.is_file()  # staged on local scratch only
    writer.abort()
    assert not final.is_file() and not writer.tmp.exists()
    with pytest.raises(integrity.MissingShard, match=r"s3://.*c/0/0/0/0/0.*missing"):
        cache.require_row(GRID, "L1_s0", 1)
    writer = cache.writer(GRID, "L1_s0", 0)
    writer.add_row(1, activation(1).transpose(1, 0, 2, 3))
    writer.commit()
    assert final.is_file() and not writer.tmp.exists()
    cache.require_row(GRID, "L1_s0", 1)
    with pytest.raises(integrity.MissingShard, match="holds no data for row 2"):
        cache.require_row(GRID, "L1_s0", 2)  # in a present shard, never written: not NaN, an error


def test_tables_on_the_bucket_are_stamped_by_etag_and_a_replaced_one_is_refused(bucket_root):
    root = bucket_root / "segments"
    art.open_or_create(root, "segment_store", 1, {"p": 1})
    tables.write_table(camera_rows([f"d/s/{i:06d}" for i in range(20)]), root / "cameras.parquet")
    tables.write_table(pa.table({"x": [1, 2, 3]}), root / "hands.parquet")
    recorded = integrity.record_tables(root, "python -m pipeline run stage=decode")
    assert sorted(recorded) == ["cameras.parquet", "hands.parquet"]
    assert set(recorded["hands.parquet"]) == {"size", "version", "sha256"}  # the ETag, no mtime
    assert tables.read_cameras(root / "cameras.parquet").num_rows == 20
    assert integrity.table_problems(root, full=True) == []

    # the same bytes put again (what `aws s3 cp` does): another ETag on some stores; the checksum
    # settles it once and the table is re-stamped
    data = (root / "hands.parquet").read_bytes()
    meta = art.read_meta(root)
    meta.extra["tables"]["hands.parquet"]["version"] = '"not-the-etag"'
    art.write_meta(root, meta)
    integrity.check_table(root / "hands.parquet")
    assert (
        art.read_meta(root).extra["tables"]["hands.parquet"]["version"]
        == storage_for(root).stat("hands.parquet").version
    )

    # the same size, other bytes: refused naming the table and the repair
    flipped = bytearray(data)
    flipped[len(flipped) // 2] ^= 0xFF
    (root / "hands.parquet").write_bytes(bytes(flipped))
    with pytest.raises(
        integrity.ChangedTable, match=r"s3://.*hands.parquet: changed since.*ETag differs.*stage=decode"
    ):
        integrity.check_table(root / "hands.parquet")
    assert integrity.table_problems(root, full=False)[0].startswith("hands.parquet: changed since")


def test_record_stamps_on_the_bucket_are_size_and_etag(bucket_root):
    root = bucket_root / "features"
    art.open_or_create(root, "feature_cache", 1, {"p": 1})
    cache = build_features(root)
    entries = [records.entry(f"d/s/{r:06d}|L1_s0", "sum", files=cache.shard_stamps(GRID, "L1_s0", r)) for r in (0, 4)]
    art.write_done_many(root, entries)
    index = art.completion_index(root)
    rows = index.positions([e["item"] for e in entries])
    assert index.stamps_hold(rows).tolist() == [True, True]
    key = cache.shard_path(GRID, "L1_s0", 4).relative_to(root)
    store = storage_for(root)
    data = store.read(key)
    store.put(key, data[:-1] + bytes([data[-1] ^ 1]))  # replaced: same size, other bytes
    assert index.stamps_hold(rows).tolist() == [True, False]
    store.delete(key)
    assert index.stamps_hold(rows).tolist() == [True, False]


def test_object_paths_join_and_name_like_paths():
    p = location("s3://lab/vidihand/arctic")
    assert (
        isinstance(p, ObjectPath)
        and str(p / "features" / "index.parquet") == "s3://lab/vidihand/arctic/features/index.parquet"
    )
    assert (
        (p / "a.parquet").name == "a.parquet"
        and (p / "a.parquet").stem == "a"
        and (p / "a.parquet").suffix == ".parquet"
    )
    assert p.parent == location("s3://lab/vidihand") and p.parent.parent.parent == location("s3://lab")
    assert (p / "x" / "y").relative_to(p) == "x/y" and location("/tmp/x") == __import__("pathlib").Path("/tmp/x")
    import pickle

    assert pickle.loads(pickle.dumps(p / "x")) == p / "x"
    with pytest.raises(TypeError):
        open(p)  # no __fspath__: a file call never turns a URL into a folder named "s3:"
