"""Batched feature shards (cache_schema/sharding.py): k segments per file, streamed by one writer,
read by zarr and by the loader's one-request reader alike; damage and loss are errors."""

from __future__ import annotations

import numpy as np
import pytest
import zarr

from cache_schema import features as feat
from cache_schema.integrity import MissingShard
from cache_schema.sharding import PARTIAL_DIR, ShardFormatError
from cache_schema.shards import ShardReader

GRID, C = "3x2x4", 8  # F_lat=3, H=2, W=4


def value(row: int, tap: str = "L1_s0") -> np.ndarray:
    """A distinct [C, F, H, W] activation per row and tap."""
    rng = np.random.default_rng(row * 31 + len(tap))
    return rng.standard_normal((C, 3, 2, 4)).astype(np.float16)


def cache_with(tmp_path, rows=6, k=4, codec="none", dtype="float16"):
    cache = feat.FeatureCache(tmp_path / "features")
    cache.create_arrays({GRID: rows}, ["L1_s0"], C, dtype, codec, shard_segments=k)
    return cache


def stream(cache, shard, rows, tap="L1_s0"):
    writer = cache.writer(GRID, tap, shard)
    for row in rows:
        writer.add_row(row, value(row, tap).transpose(1, 0, 2, 3))
    writer.keep_rows_from_existing([r for r in writer.rows if r not in rows])
    writer.commit()
    return writer


def shard_files(cache, tap="L1_s0"):
    return sorted(p for p in (cache.root / feat.FEATURES / GRID / tap / "c").rglob("*") if p.is_file())


@pytest.mark.parametrize("codec", ["none", "zstd"])
def test_streamed_shards_read_back_by_zarr_and_the_loader_bit_for_bit(tmp_path, codec):
    cache = cache_with(tmp_path, codec=codec)
    stream(cache, 0, [0, 1, 2, 3])
    stream(cache, 1, [4, 5])  # the last shard holds fewer rows than k
    assert len(shard_files(cache)) == 2  # six segments, two files
    array = zarr.open_array(cache.root / feat.FEATURES / GRID / "L1_s0", mode="r")
    reader = ShardReader(cache, GRID, "L1_s0")
    assert reader.fast == (codec == "none")
    for row in range(6):
        np.testing.assert_array_equal(np.asarray(array[row]), value(row))  # zarr reads our file
        out = np.empty((3, C, 2, 4), np.float16)
        reader.read_into(row, out)
        np.testing.assert_array_equal(out.transpose(1, 0, 2, 3), value(row))
    assert not list((cache.root / PARTIAL_DIR).iterdir())  # nothing left behind


def test_a_row_never_written_in_a_present_shard_is_missing_not_nan(tmp_path):
    cache = cache_with(tmp_path)
    stream(cache, 0, [0, 2])
    with pytest.raises(MissingShard, match="holds no data for row 1 of 3x2x4/L1_s0"):
        cache.read(GRID, "L1_s0", 1)
    with pytest.raises(MissingShard, match="holds no data for row 3"):
        ShardReader(cache, GRID, "L1_s0").read_into(3, np.empty((3, C, 2, 4), np.float16))
    with pytest.raises(MissingShard, match="is missing"):  # shard 1 was never written at all
        cache.read(GRID, "L1_s0", 4)


def test_rewriting_part_of_a_shard_keeps_the_rest_byte_for_byte(tmp_path):
    cache = cache_with(tmp_path)
    stream(cache, 0, [0, 1, 2, 3])
    reader = ShardReader(cache, GRID, "L1_s0")
    out = np.empty((3, C, 2, 4), np.float16)
    reader.read_into(1, out)  # the reader now holds this shard's index
    new = -value(1)
    writer = cache.writer(GRID, "L1_s0", 0)
    writer.add_row(1, new.transpose(1, 0, 2, 3))
    assert writer.keep_rows_from_existing() == [0, 2, 3]
    writer.commit()
    for row in (0, 2, 3):
        np.testing.assert_array_equal(cache.read(GRID, "L1_s0", row), value(row))
    reader.read_into(1, out)  # a rewritten shard is another file: its new index is read
    np.testing.assert_array_equal(out.transpose(1, 0, 2, 3), new)
    # FeatureCache.write is the one-row form of the same thing.
    assert cache.write(GRID, "L1_s0", 2, -value(2)) == feat.array_checksum(-value(2))
    np.testing.assert_array_equal(cache.read(GRID, "L1_s0", 1), new)
    np.testing.assert_array_equal(cache.read(GRID, "L1_s0", 2), -value(2))


def test_a_writer_killed_before_commit_leaves_the_old_shard_and_its_temp_is_cleared(tmp_path):
    cache = cache_with(tmp_path)
    stream(cache, 0, [0, 1, 2, 3])
    before = shard_files(cache)[0].read_bytes()
    dying = cache.writer(GRID, "L1_s0", 0)
    dying.add_row(0, (value(0) * 2).transpose(1, 0, 2, 3))
    dying.file.flush()  # as far as a kill -9 would leave it: a temporary file, never the shard
    assert shard_files(cache)[0].read_bytes() == before
    assert len(list((cache.root / PARTIAL_DIR).iterdir())) == 1
    stream(cache, 0, [0, 1, 2, 3])  # the next writer of that shard removes the dead one's file
    assert not list((cache.root / PARTIAL_DIR).iterdir())
    assert shard_files(cache)[0].read_bytes() == before  # same input, same bytes


def test_a_damaged_shard_index_is_an_error_naming_the_file(tmp_path):
    cache = cache_with(tmp_path)
    stream(cache, 0, [0, 1])
    path = cache.shard_path(GRID, "L1_s0", 0)
    blob = bytearray(path.read_bytes())
    blob[-10] ^= 0xFF  # inside the index
    path.write_bytes(bytes(blob))
    with pytest.raises(OSError, match=f"{path}: shard index checksum mismatch"):
        cache.read(GRID, "L1_s0", 0)
    path.write_bytes(bytes(blob[:-3]))
    with pytest.raises(OSError, match=str(path)):
        ShardReader(cache, GRID, "L1_s0").read_into(0, np.empty((3, C, 2, 4), np.float16))


def test_a_cache_keeps_its_layout_and_one_made_before_batching_is_read(tmp_path):
    old = cache_with(tmp_path / "old", rows=3, k=1)  # the layout of caches made before batching
    for row in range(3):
        old.write(GRID, "L1_s0", row, value(row))
    assert len(shard_files(old)) == 3
    # A later run asking for 8 per shard adds a tap in the cache's own layout.
    old.create_arrays({GRID: 3}, ["L1_s0", "L2_s0"], C, "float16", "none", shard_segments=8)
    assert old.attrs()["shard_segments"] == 1 and old.layout(GRID, "L2_s0").rows_per_shard == 1
    np.testing.assert_array_equal(old.read(GRID, "L1_s0", 2), value(2))


def test_a_layout_the_writer_does_not_know_is_refused_with_the_rebuild_command(tmp_path):
    path = tmp_path / "features" / feat.FEATURES / GRID / "L1_s0"
    zarr.create_array(path, shape=(2, C, 3, 2, 4), dtype="float16", chunks=(1, C, 3, 2, 4))  # unsharded
    with pytest.raises(ShardFormatError, match="sharding_indexed.*stage=extract force=true"):
        feat.FeatureCache(tmp_path / "features").layout(GRID, "L1_s0")
