"""Shard files of the segment and latent stores: a missing one is an error, never zeros; a
segment that is all fill value (a black clip, all-zero latents) still has its file."""

from __future__ import annotations

import numpy as np
import pytest

from cache_schema import integrity
from cache_schema.latents import CONTROL, LatentCache
from cache_schema.segments import SegmentStore


@pytest.mark.parametrize("shard_segments", [1, 2])
def test_a_black_segment_is_stored_and_a_lost_shard_is_an_error(tmp_path, shard_segments):
    store = SegmentStore(tmp_path / "segments")
    store.create_arrays({"5x16x24": 4}, shard_segments=shard_segments)
    black = np.zeros((5, 16, 24, 3), np.uint8)
    texture = np.random.default_rng(0).integers(0, 255, (5, 16, 24, 3), dtype=np.uint8)
    if shard_segments == 1:
        store.write_segment("5x16x24", 0, black)
        store.write_segment("5x16x24", 1, texture)
    else:
        store.write_segments("5x16x24", {0: black, 1: texture})
    np.testing.assert_array_equal(store.read_segment("5x16x24", 0), black)  # zarr kept no file for it itself
    np.testing.assert_array_equal(store.read_segment("5x16x24", 1), texture)
    with pytest.raises(integrity.MissingShard, match=r"row 2 of segments/frames.zarr/5x16x24.*missing"):
        store.read_segment("5x16x24", 2)  # never written: zarr would have returned zeros


def test_a_damaged_frame_shard_is_replaced_whole_by_the_next_write(tmp_path):
    store = SegmentStore(tmp_path / "segments")
    store.create_arrays({"5x16x24": 2})
    frames = np.random.default_rng(1).integers(0, 255, (5, 16, 24, 3), dtype=np.uint8)
    store.write_segment("5x16x24", 1, frames)
    import zarr

    array = zarr.open_array(tmp_path / "segments" / "frames.zarr" / "5x16x24", mode="r")
    shard = integrity.shard_file(tmp_path / "segments" / "frames.zarr" / "5x16x24", array, 1)
    shard.write_bytes(shard.read_bytes()[:100])  # truncated: its index is gone
    with pytest.raises(Exception):
        store.read_segment("5x16x24", 1)
    store.write_segment("5x16x24", 1, frames)  # a rerun's write: not a read-modify-write of the wreck
    np.testing.assert_array_equal(store.read_segment("5x16x24", 1), frames)


@pytest.mark.parametrize("shard_segments", [1, 2])
def test_all_zero_latents_are_stored_and_a_lost_latent_is_an_error(tmp_path, shard_segments):
    cache = LatentCache(tmp_path / "latents")
    cache.create_arrays({"2x2x3": 4}, ["skeleton"], "float16", shard_segments=shard_segments)
    zero = np.zeros((16, 2, 2, 3), np.float32)
    cache.write("2x2x3", CONTROL, 0, zero)
    np.testing.assert_array_equal(cache.read("2x2x3", CONTROL, 0), zero)
    if shard_segments == 1:
        with pytest.raises(integrity.MissingShard, match="missing"):
            cache.read("2x2x3", CONTROL, 1)
    with pytest.raises(integrity.MissingShard, match="missing"):
        cache.read("2x2x3", CONTROL, 3)
