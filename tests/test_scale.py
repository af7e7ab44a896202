"""The corpus-scale simulation of benchmarks/scale.py at N = 20,000 (the same code path as at 1 M):
fabricated records of an extract run, then plan, status, index rebuild, resume-verify and merge.
Counts only; the times are the benchmark's business."""

from __future__ import annotations

import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

import scale  # noqa: E402

N = 20_000


@pytest.mark.slow
def test_a_20k_segment_run_plans_reports_and_resumes_through_batched_records(tmp_path):
    result = scale.run(N, tmp_path, shard_segments=8, per_decode_item=64)
    assert result["items"] == N
    assert (result["status_state"], result["status_done"]) == ("complete", N)
    assert result["index_rows"] == N and result["todo"] == 0
    assert result["record_files"] == N // 8
    # one shard and one record per 8 segments, plus the artifact's few fixed files
    assert 2 * (N // 8) <= result["files"]["features"] <= 2 * (N // 8) + 10
    assert result["features_files_old_layout"] - result["files"]["features"] == 2 * (N - N // 8)
    merged = pq.read_table(tmp_path / "segments" / "cameras.parquet")
    assert merged.num_rows == N and merged.column("segment_id").to_pylist() == sorted(scale.segment_ids(N))


def test_egodex_planning_probes_each_episode_once_while_its_files_are_unchanged(tmp_path, monkeypatch):
    import os

    from test_source_egodex import write_episode

    from vidihand.sources.egodex import EgoDexSource

    monkeypatch.setenv("VIDIHAND_CACHE", str(tmp_path / "cache"))
    task = tmp_path / "egodex" / "part1" / "pour"
    for i in range(3):
        write_episode(task, i, 6, seed=i, K=None)
    probes = []
    real = EgoDexSource._probe
    monkeypatch.setattr(EgoDexSource, "_probe", lambda self, *a: probes.append(a[1].name) or real(self, *a))
    first = EgoDexSource(str(tmp_path / "egodex")).sequences()
    assert sorted(probes) == ["0.mp4", "1.mp4", "2.mp4"] and all(i.num_frames == 6 for i in first)
    probes.clear()
    assert EgoDexSource(str(tmp_path / "egodex")).sequences() == first and probes == []  # from the listing cache
    st = (task / "1.mp4").stat()
    os.utime(task / "1.mp4", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # replaced footage: probed again
    assert EgoDexSource(str(tmp_path / "egodex")).sequences() == first and probes == ["1.mp4"]
