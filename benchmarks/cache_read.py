"""Feature-cache read throughput: GB/s of feature tensors out of the loader vs raw reads of the same files.

    python benchmarks/cache_read.py [--segments 64] [--channels 1536] [--grid 6x30x42] [--batch-size 8]
                                    [--workers 2,4] [--repeats 3] [--shard-segments 8] [--root DIR] [--keep]

Builds a feature cache with `FeatureCache` (random float16 activations, `--shard-segments`
segments per shard file written by the extract stage's streaming writer, no codec: the extract
stage's defaults) plus the small segment-store tables the loader joins,
then in the same run, over the same files:
  raw        open() + read() of every shard file, one after the other (the baseline)
  raw xN     the same with N threads (what N parallel readers could get from the disk)
  zarr       FeatureCache.read per segment (zarr's codec pipeline)
  loader ... build_loader(...) epochs: synchronous, thread workers, DataLoader process workers
Warm: files in the page cache (best of --repeats). Cold: page cache dropped before every pass,
with `echo 3 > /proc/sys/vm/drop_caches` when permitted, else posix_fadvise(DONTNEED) per file
(evicts exactly these files, no root needed). The ratio column is against `raw`.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa

from cache_schema import artifact as art
from cache_schema import features as feat
from cache_schema import segments as seg
from cache_schema import tables
from vidihand.data import build_loader

TAP = "L15_s34"


def build_cache(root: Path, segments: int, channels: int, grid: str, shard_segments: int = 8) -> list[Path]:
    f, h, w = feat.parse_grid(grid)
    t, h_pad, w_pad = 4 * (f - 1) + 1, 16 * h, 16 * w
    seg_grid = seg.grid_name(t, h_pad, w_pad)
    store, cache = seg.SegmentStore(root / "segments"), feat.FeatureCache(root / "features")
    ids = [seg.segment_id("bench", f"seq{i:03d}", 0) for i in range(segments)]
    cams = [
        dict(
            segment_id=s,
            dataset="bench",
            sequence=s.split("/")[1],
            start_frame=0,
            num_frames=t,
            fps=30.0,
            width=w_pad - 8,
            height=h_pad,
            fx=500.0,
            fy=500.0,
            cx=w_pad / 2,
            cy=h_pad / 2,
            split="train",
        )
        for s in ids
    ]
    index = pa.Table.from_pylist(
        [dict(segment_id=s, grid=seg_grid, row=i) for i, s in enumerate(ids)], schema=seg.INDEX_SCHEMA
    )
    store.write_item_tables("bench", tables.cameras_table(cams), tables.empty_hands_table(), index)
    store.finalize(["bench"])
    cache.create_arrays({grid: segments}, [TAP], channels, "float16", shard_segments=shard_segments)
    cache.write_index(
        pa.Table.from_pylist(
            [dict(segment_id=s, grid=grid, row=i, split="train", num_frames=t) for i, s in enumerate(ids)],
            schema=feat.INDEX_SCHEMA,
        )
    )
    rng = np.random.default_rng(0)
    base = rng.standard_normal((channels, f, h, w), dtype=np.float32).astype(np.float16)
    entries = []
    for first in range(0, segments, shard_segments):
        writer = cache.writer(grid, TAP, first // shard_segments)  # as an extract actor streams a shard
        for i in range(first, min(first + shard_segments, segments)):
            array = np.roll(base, i, axis=0)  # distinct bytes per segment without 64 RNG passes
            writer.add_row(i, np.ascontiguousarray(array.transpose(1, 0, 2, 3)))
            entries.append((ids[i], i, feat.array_checksum(array)))
        writer.commit()
    for sid, i, checksum in entries:
        art.write_done(root / "features", feat.item_id(sid, TAP), checksum, {"grid": grid, "row": i})
    os.sync()
    return shard_files(cache, grid, segments)


def shard_files(cache: feat.FeatureCache, grid: str, segments: int) -> list[Path]:
    return sorted({cache.shard_path(grid, TAP, i) for i in range(segments)})


def drop_page_cache(files: list[Path]) -> str:
    try:
        with open("/proc/sys/vm/drop_caches", "w") as fh:
            fh.write("3\n")
        return "drop_caches"
    except OSError:
        for path in files:
            fd = os.open(path, os.O_RDONLY)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            os.close(fd)
        return "fadvise"


def read_raw(files: list[Path], threads: int = 1) -> int:
    def one(path: Path) -> int:
        with open(path, "rb") as fh:
            return len(fh.read())

    if threads == 1:
        return sum(one(p) for p in files)
    with ThreadPoolExecutor(threads) as pool:
        return sum(pool.map(one, files))


def read_raw_batched(files: list[Path], batch_size: int, segment_bytes: int) -> int:
    """Raw bytes, one segment's worth per read, into one reused batch-sized buffer: the
    destination footprint a loader must have (B segments alive at once), where `raw` re-reads
    whole files into one cache-resident buffer."""
    view = memoryview(bytearray(segment_bytes * batch_size))
    total, slot = 0, 0
    for path in files:
        fd = os.open(path, os.O_RDONLY)
        size = os.fstat(fd).st_size
        for offset in range(0, size, segment_bytes):
            n = min(segment_bytes, size - offset)
            total += os.preadv(fd, [view[slot * segment_bytes :][:n]], offset)
            slot = (slot + 1) % batch_size
        os.close(fd)
    return total


def read_zarr(root: Path, grid: str, segments: int) -> int:
    cache = feat.FeatureCache(root / "features")
    return sum(cache.read(grid, TAP, i).nbytes for i in range(segments))


def make_loader(root: Path, batch_size: int, **kw):
    return build_loader(
        root / "features", root / "segments", TAP, split="train", batch_size=batch_size, seed=0, drop_last=False, **kw
    )


def read_loader(loader) -> int:
    """One epoch; the loader is built outside the timing (its catalog is read once per run)."""
    return sum(b.features.numel() * b.features.element_size() for b in loader)


def measure(fn, files: list[Path], repeats: int, cold: bool) -> tuple[float, str]:
    """Best GB/s over `repeats` passes (each after a cache drop when cold)."""
    best, how = 0.0, "warm"
    for _ in range(repeats):
        if cold:
            how = drop_page_cache(files)
        started = time.perf_counter()
        nbytes = fn()
        best = max(best, nbytes / (time.perf_counter() - started) / 1e9)
    return best, how


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--segments", type=int, default=64)
    parser.add_argument("--channels", type=int, default=1536)
    parser.add_argument("--grid", default="6x30x42", help="F_lat x H_pat x W_pat")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--workers", default="2,4", help="comma-separated worker counts to try")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--shard-segments", type=int, default=8, help="segments per shard file")
    parser.add_argument("--root", default=None, help="where to build the cache (default: a temp folder)")
    parser.add_argument("--keep", action="store_true", help="keep the cache for another run")
    parser.add_argument("--no-cold", action="store_true")
    args = parser.parse_args()
    workers = [int(w) for w in args.workers.split(",") if w]
    root = Path(args.root) if args.root else Path(tempfile.mkdtemp(prefix="vidihand-bench-cache-"))
    try:
        if not (root / "features" / feat.INDEX).exists():
            built = time.perf_counter()
            files = build_cache(root, args.segments, args.channels, args.grid, args.shard_segments)
            print(f"built cache in {time.perf_counter() - built:.1f} s")
        else:
            files = shard_files(feat.FeatureCache(root / "features"), args.grid, args.segments)
        total = sum(p.stat().st_size for p in files) / 1e9
        f, h, w = feat.parse_grid(args.grid)
        segment_bytes = args.channels * f * h * w * 2  # float16
        methods = {"raw": lambda: read_raw(files)}
        methods.update({f"raw x{n} threads": (lambda n=n: read_raw(files, n)) for n in workers})
        batched = f"raw -> batch buffer (B={args.batch_size})"
        methods[batched] = lambda: read_raw_batched(files, args.batch_size, segment_bytes)
        methods["zarr FeatureCache.read"] = lambda: read_zarr(root, args.grid, args.segments)
        loaders = {"loader, in process": make_loader(root, args.batch_size)}
        for n in workers:
            loaders[f"loader, {n} thread workers"] = make_loader(
                root, args.batch_size, num_workers=n, worker_type="thread"
            )
            loaders[f"loader, {n} process workers"] = make_loader(
                root, args.batch_size, num_workers=n, worker_type="process"
            )
        methods.update({name: (lambda ld=ld: read_loader(ld)) for name, ld in loaders.items()})
        print(
            f"{args.segments} segments x [{args.channels}, {args.grid.replace('x', ', ')}] float16 = "
            f"{total:.2f} GB, batch {args.batch_size}, {os.cpu_count()} CPUs"
        )
        for cold in [False] if args.no_cold else [False, True]:
            methods["raw"]()  # warm the page cache (and every import) before the warm table
            rows = {name: measure(fn, files, args.repeats, cold) for name, fn in methods.items()}
            baseline, how = rows["raw"]
            batched_gbs = rows[batched][0]
            print(f"\n{'cold (' + how + ')' if cold else 'warm page cache'}:")
            print(f"  {'method':34s} {'GB/s':>7s} {'vs raw':>7s} {'vs raw->batch':>14s}")
            for name, (gbs, _) in rows.items():
                print(f"  {name:34s} {gbs:7.2f} {gbs / baseline:7.2f} {gbs / batched_gbs:14.2f}")
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
