"""fp16 overflow accounting and bfloat16 as a feature-cache dtype (issue 15, point 8)."""

from __future__ import annotations

import logging

import numpy as np
import torch

from cache_schema import features as feat
from cache_schema.shards import ShardReader
from pipeline.settings import problems
from vidihand.backbone.cast import cast_report, from_cache_array, to_cache_array


def activation():
    x = torch.linspace(-1, 1, 2 * 3 * 2 * 2).reshape(2, 3, 2, 2)  # [C, F, H, W]
    x[0, 0, 0, 0] = 70000.0  # rounds to inf in float16 (max 65504)
    x[0, 1, 0, 0] = -1e6
    x[1, 0, 0, 0] = 1e-9  # below float16's smallest subnormal: flushed to 0
    x[1, 2, 1, 1] = 3.0
    return x


def test_cast_report_counts_overflow_and_flush_per_channel_and_warns_with_the_fix(caplog):
    with caplog.at_level(logging.WARNING, logger="vidihand.backbone.cast"):
        report = cast_report(activation(), "float16", "extract: a/s/000000 L15_s2")
    assert (report["overflow"], report["flushed_to_zero"], report["nonfinite"]) == (2, 1, 0)
    assert report["channel_max_abs"] == [1e6, 3.0] and report["max_abs"] == 1e6
    (message,) = [r.getMessage() for r in caplog.records]
    assert "a/s/000000 L15_s2: 2 activation value(s) exceed float16" in message
    assert "extract.dtype=bfloat16" in message
    bf16 = cast_report(activation(), "bfloat16")
    assert (bf16["overflow"], bf16["flushed_to_zero"]) == (0, 0)  # float32's range


def test_bfloat16_cache_round_trips_through_zarr_and_the_shard_reader(tmp_path):
    cache = feat.FeatureCache(tmp_path / "features")
    grid = feat.grid_name(3, 2, 2)
    cache.create_arrays({grid: 2}, ["L1_s0"], 2, "bfloat16")
    assert cache.attrs()["dtype"] == "bfloat16"
    x = activation()
    cache.write(grid, "L1_s0", 1, to_cache_array(x, "bfloat16"))
    stored = from_cache_array(cache.read(grid, "L1_s0", 1), "bfloat16")
    assert stored.dtype == torch.bfloat16
    assert torch.equal(stored, x.to(torch.bfloat16))  # 70000 and -1e6 kept (to bf16 precision)
    assert float(stored[0, 0, 0, 0]) == float(torch.tensor(70000.0).to(torch.bfloat16))
    reader = ShardReader(cache, grid, "L1_s0")
    out = np.empty((3, 2, 2, 2), reader.dtype)
    reader.read_into(1, out)
    torch.testing.assert_close(from_cache_array(out, "bfloat16").permute(1, 0, 2, 3), x.to(torch.bfloat16))
    try:
        cache.write(grid, "L1_s0", 0, x.numpy())  # float32 values would be cast to bits silently
    except ValueError as exc:
        assert "bfloat16 cache stores uint16 bits" in str(exc)
    else:
        raise AssertionError("a float32 array was written into a bfloat16 cache")
    assert problems({"extract": {"dtype": "int8"}}) == [
        "extract.dtype='int8' is not allowed; allowed: float16, bfloat16, float32"
    ]
