"""Plans, status, resume and merged tables at corpus scale: a fabricated N-segment run, no pixels.

    python benchmarks/scale.py [--n 1000000] [--shard-segments 8] [--segments-per-decode-item 8]
                               [--root DIR] [--keep]

Fabricates, with the stores' own code paths where it matters:
  segments/   artifact.json, cameras.parquet + index.parquet of N segments (one EgoDex-size grid),
              and the per-item table parts of the decode items (N / segments-per-decode-item)
  features/   the feature cache of one tap as extract leaves it: one (empty) shard file per
              `--shard-segments` segments, stamped in one completion record per shard
              (cache_schema/records.py's record format, without the fsync per record)
then times, each through the pipeline's own code:
  identity       the backbone identity the plan hashes (once per run, independent of N)
  plan           ExtractStage.plan: N work items from the segment store's tables
  status         ExtractStage.status: saved completion index + one stat per shard + table checks
  index rebuild  the completion index rebuilt from the record files alone (index deleted)
  resume-verify  ExtractStage._todo: what a rerun skips (cheap check: size + mtime per shard)
  merge          SegmentStore.finalize over every decode item's table parts (the merged tables)
and counts files per artifact (and the layout before batching, one shard and one record per
(segment, tap), for comparison),
and reports the peak RSS of this process. The test suite runs the same code at N = 20,000
(tests/test_scale.py).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from cache_schema import artifact as art  # noqa: E402
from cache_schema import features as feat  # noqa: E402
from cache_schema import layout, records, tables  # noqa: E402
from cache_schema import segments as seg  # noqa: E402
from pipeline.config import load_config  # noqa: E402
from pipeline.context import RunContext  # noqa: E402

TAP = "L15_s7"  # the tiny backbone's default tap (10 steps)
GRID = "81x480x864"  # EgoDex after resize + pad


def overrides(root: Path) -> list[str]:
    return [f"paths.root={root}", "backbone=tiny", "finetune.enabled=false", f"extract.taps=[{TAP}]"]


def segment_ids(n: int) -> list[str]:
    # EgoDex-like: part/task/episode, a few segments per episode
    return [f"egodex/part{i % 5 + 1}/task{(i // 3) % 2000:04d}/{i // 3:07d}/{(i % 3) * 81:06d}" for i in range(n)]


def fabricate_segments(root: Path, n: int, per_decode_item: int) -> list[str]:
    store_root = root / "segments"
    art.open_or_create(store_root, layout.SEGMENTS.name, layout.SEGMENTS.version, {"fabricated": n}, {"grids": {}})
    meta = art.read_meta(store_root)
    meta.extra["grids"] = {GRID: n}
    art.write_meta(store_root, meta)
    ids = segment_ids(n)
    cams = pa.table(
        {
            "segment_id": ids,
            "dataset": ["egodex"] * n,
            "sequence": [s.rsplit("/", 1)[0].split("/", 1)[1] for s in ids],
            "start_frame": pa.array([int(s.rsplit("/", 1)[1]) for s in ids], pa.int32()),
            "num_frames": pa.array(np.full(n, 81), pa.int32()),
            "fps": pa.array(np.full(n, 30.0), pa.float32()),
            "width": pa.array(np.full(n, 853), pa.int32()),
            "height": pa.array(np.full(n, 480), pa.int32()),
            "fx": pa.array(np.full(n, 327.4), pa.float32()),
            "fy": pa.array(np.full(n, 327.4), pa.float32()),
            "cx": pa.array(np.full(n, 426.7), pa.float32()),
            "cy": pa.array(np.full(n, 240.0), pa.float32()),
            "split": ["train"] * n,
        },
        schema=tables.CAMERAS_SCHEMA,
    )
    index = pa.table({"segment_id": ids, "grid": [GRID] * n, "row": pa.array(np.arange(n), pa.int64())})
    store = seg.SegmentStore(store_root)
    # per decode item: its parts of the three tables (what finalize merges); no hands (no pixels)
    stems = []
    empty_hands = tables.empty_hands_table()
    for start in range(0, n, per_decode_item):
        stem = f"item{start:08d}"
        sl = slice(start, start + per_decode_item)
        folder = store.item_dir(stem)
        folder.mkdir(parents=True, exist_ok=True)
        import pyarrow.parquet as pq

        pq.write_table(cams.slice(sl.start, per_decode_item), folder / seg.CAMERAS)
        pq.write_table(empty_hands, folder / seg.HANDS)
        pq.write_table(index.slice(sl.start, per_decode_item), folder / seg.INDEX)
        stems.append(stem)
    tables.write_table(cams, store_root / seg.CAMERAS)
    tables.write_table(empty_hands, store_root / seg.HANDS)
    tables.write_table(index, store_root / seg.INDEX)
    return stems


def fabricate_features(root: Path, ctx: RunContext, shard_segments: int) -> int:
    """The feature artifact as a finished extract leaves it (one tap); returns record files written."""
    from stages.extract import ExtractStage

    stage = ExtractStage()
    plan = stage.planned(ctx)
    froot = plan.root
    art.open_or_create(froot, plan.schema.name, plan.schema.version, plan.provenance_inputs, plan.meta)
    feat.FeatureCache(froot).write_index(plan.data["index"])
    shards = froot / "shards"  # a flat stand-in for zarr's c/<shard>/0/0/0/0 (same stat per file)
    (froot / records.DONE_DIR).mkdir(exist_ok=True)
    count = 0
    by_shard: dict[int, list] = {}  # one grid: rows [s*k, (s+1)*k) are one shard, one payload, one record
    for item in plan.items:
        by_shard.setdefault(item.payload["row"] // shard_segments, []).append(item)
    for shard, items in sorted(by_shard.items()):
        path = shards / str(shard // 1000) / str(shard % 1000)
        if not path.parent.is_dir():
            path.parent.mkdir(parents=True)
        path.touch()
        stamp = [records.stamp(froot, path)]
        entries = [
            records.entry(item.item_id, "0" * 64, {"grid": item.payload["grid"], "row": item.payload["row"]}, stamp)
            for item in items
        ]
        name, text = records.record_body(entries)
        (froot / records.DONE_DIR / name).write_text(text)  # no fsync: fabrication only
        count += 1
    art.write_finalized(froot, sorted(it.item_id for it in plan.items))
    records.CompletionIndex.load(froot)  # what the end of the extract run leaves: the saved index
    from cache_schema import integrity

    integrity.record_tables(froot, "python -m pipeline run stage=extract")
    return count


def count_files(folder: Path) -> int:
    return sum(len(files) for _, _, files in os.walk(folder))


def timed(name: str, fn, results: dict):
    started = time.perf_counter()
    value = fn()
    results[name] = time.perf_counter() - started
    print(f"  {name:<15} {results[name]:8.2f} s", flush=True)
    return value


def run(n: int, root: Path, shard_segments: int = 8, per_decode_item: int = 8) -> dict:
    from stages.extract import ExtractStage

    results: dict = {"n": n, "shard_segments": shard_segments}
    print(f"fabricating a {n:,}-segment run under {root} ...", flush=True)
    started = time.perf_counter()
    stems = fabricate_segments(root, n, per_decode_item)
    cfg = load_config(overrides(root))
    records_written = fabricate_features(root, RunContext(cfg), shard_segments)
    results["fabricate_s"] = time.perf_counter() - started
    print(f"  (fabricated in {results['fabricate_s']:.0f} s)")

    stage = ExtractStage()
    ctx = RunContext(cfg)
    timed("identity", lambda: stage._identity(ctx), results)  # the tiny backbone's hash: once per run, any N
    plan = timed("plan", lambda: stage.planned(ctx), results)
    results["items"] = len(plan.items)
    art.forget_index(plan.root)
    status = timed("status", lambda: stage.status(ctx), results)
    results["status_state"], results["status_done"] = status.state, status.done
    (plan.root / records.DONE_DIR / records.INDEX_FILE).unlink()
    art.forget_index(plan.root)
    rebuilt = timed("index rebuild", lambda: records.CompletionIndex.load(plan.root), results)
    results["index_rows"] = len(rebuilt)
    art.forget_index(plan.root)
    todo = timed("resume-verify", lambda: stage._todo(plan), results)
    results["todo"] = len(todo)
    timed("merge", lambda: seg.SegmentStore(root / "segments").finalize(stems), results)

    files = {name: count_files(root / name) for name in ("segments", "features")}
    results["files"] = files
    results["record_files"] = records_written
    results["files_per_segment"] = {k: v / n for k, v in files.items()}
    # the layout before batching: one shard and one record file per (segment, tap), not per k
    results["features_files_old_layout"] = files["features"] + 2 * (len(plan.items) - records_written)
    results["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"  peak RSS        {results['peak_rss_mb']:8.0f} MB")
    print(
        f"  files: segments {files['segments']:,} ({files['segments'] / n:.3f}/segment), features "
        f"{files['features']:,} ({files['features'] / n:.3f}/segment; {records_written:,} record files; "
        f"one shard and one record per segment would make it {results['features_files_old_layout']:,})"
    )
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--n", type=int, default=1_000_000)
    parser.add_argument("--shard-segments", type=int, default=8)
    parser.add_argument("--segments-per-decode-item", type=int, default=8)
    parser.add_argument("--root", type=Path, default=None)
    parser.add_argument("--keep", action="store_true")
    args = parser.parse_args()
    root = args.root or Path(tempfile.mkdtemp(prefix="vidihand-scale-"))
    try:
        results = run(args.n, root, args.shard_segments, args.segments_per_decode_item)
        print(json.dumps(results, indent=1))
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
