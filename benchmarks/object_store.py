"""Feature reads from an S3 API against local disk, through the node-local cache, and request counts.

    python benchmarks/object_store.py [--shards 12] [--shard-mb 16] [--segments-per-shard 4] [--items 20000]

Starts moto's S3 server on 127.0.0.1 (tests/s3server.py; stopped at the end), writes `--shards`
shard files of `--shard-mb` MB to a bucket and to a local folder, and prints:

- read throughput of whole shards (GB/s) read in place on local disk, straight from the
  loopback S3 server, and through the node cache (`cache_schema/node_cache.py`) cold (every shard
  downloaded) and warm (every shard on the node's disk), each also as a ratio to local disk;
- requests per segment: the loader's with a cold and a warm node cache, and a status's
  (`CompletionIndex.load`) over `--items` completed items in records of 100, the first time (the
  index is built) and after;
- the requests of `decode` and `extract` run through the CLI on the bucket (the demo's synthetic
  dataset, `--sequences` and twice as many sequences of `--frames` frames, a private Ray),
  counted by kind at the endpoint by a forwarding proxy (tests/s3server.py `EndpointProxy`):
  every request of the driver and of its workers, zarr's included; the difference between the
  two sizes is the cost per added segment. `--no-stages` leaves this part out.

Loopback numbers say nothing about a cloud's bandwidth or latency: read the ratios and the
request counts, not the GB/s. The local folder is read from the page cache after the write.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))  # the loopback server helper


def timed_read(paths_or_keys, read) -> float:
    start = time.perf_counter()
    total = sum(len(read(k)) for k in paths_or_keys)
    return total / (time.perf_counter() - start) / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shards", type=int, default=12)
    parser.add_argument("--shard-mb", type=float, default=16.0)
    parser.add_argument("--segments-per-shard", type=int, default=4)
    parser.add_argument("--items", type=int, default=20000)
    parser.add_argument("--sequences", type=int, default=4, help="synthetic sequences of the smaller run (and 2x)")
    parser.add_argument("--frames", type=int, default=51, help="frames per sequence (3 segments of 17)")
    parser.add_argument("--no-stages", action="store_true", help="skip the decode and extract runs")
    args = parser.parse_args()

    from s3server import start_server

    from cache_schema import artifact as art
    from cache_schema import records
    from cache_schema.node_cache import NodeCache
    from cache_schema.storage import open_storage

    server = start_server()
    try:
        os.environ.update(server.env())
        bucket = server.new_bucket()
        remote = open_storage(f"s3://{bucket}/features")
        with tempfile.TemporaryDirectory() as tmp:
            local = open_storage(Path(tmp) / "features")
            size = int(args.shard_mb * 1e6)
            keys = [f"features.zarr/L1/c/{i}/0/0/0/0" for i in range(args.shards)]
            for i, key in enumerate(keys):
                data = os.urandom(size)
                remote.put(key, data)
                local.put(key, data)

            rows = [("local disk, in place", timed_read([local.path(k) for k in keys], Path.read_bytes))]
            part = size // args.segments_per_shard
            ranges = [(k, j * part) for k in keys for j in range(args.segments_per_shard)]
            before = remote.requests
            rows.append(
                (
                    "S3, a ranged GET per segment, no cache",
                    timed_read(ranges, lambda r: remote.read_range(r[0], r[1], part)),
                )
            )
            direct_requests = remote.requests - before
            cache = NodeCache(remote, Path(tmp) / "node", limit_bytes=2 * size * args.shards)
            before = remote.requests
            rows.append(("S3 -> node cache, cold", timed_read(keys, lambda k: cache.fetch(k).read_bytes())))
            cold_requests = remote.requests - before
            before = remote.requests
            rows.append(("S3 -> node cache, warm", timed_read(keys, lambda k: cache.fetch(k).read_bytes())))
            warm_requests = remote.requests - before
            cache.close()

            base = rows[0][1]
            print(f"{args.shards} shards of {args.shard_mb:g} MB ({args.segments_per_shard} segments each)\n")
            print("| read | GB/s | ratio to local disk |\n|---|---|---|")
            for name, rate in rows:
                print(f"| {name} | {rate:.2f} | {rate / base:.2f} |")

            segments = args.shards * args.segments_per_shard
            root = f"s3://{bucket}/status"
            art.open_or_create(root, "feature_cache", 1, {"benchmark": 1})
            for first in range(0, args.items, 100):
                n = min(100, args.items - first)
                art.write_done_many(root, [records.entry(f"d/s/{i:07d}", "x") for i in range(first, first + n)])
            status_store = art.storage_for(root)
            before = status_store.requests
            records.CompletionIndex.load(root)
            build = status_store.requests - before
            before = status_store.requests
            records.CompletionIndex.load(root)
            again = status_store.requests - before

            print("\n| requests | per segment | total |\n|---|---|---|")
            ranged = direct_requests
            print(f"| loader, no cache (a ranged GET per segment) | {ranged / segments:.3f} | {ranged} |")
            print(f"| loader, node cache cold | {cold_requests / segments:.3f} | {cold_requests} |")
            print(f"| loader, node cache warm | {warm_requests / segments:.3f} | {warm_requests} |")
            print(f"| status, index built ({args.items} items) | {build / args.items:.4f} | {build} |")
            print(f"| status, index saved | {again / args.items:.5f} | {again} |")
            if not args.no_stages:
                stage_requests(server, f"s3://{bucket}/runs/demo", args.sequences, args.frames, Path(tmp))
    finally:
        server.stop()


KINDS = ("GET", "ranged GET", "HEAD", "LIST", "PUT", "multipart part", "POST", "DELETE")


def stage_requests(server, root: str, sequences: int, frames: int, tmp: Path) -> None:
    """decode, then extract, through the CLI on two run trees, of `sequences` and twice as many
    sequences; every request counted at the endpoint. The difference between the two sizes is
    what one more segment costs; the rest is each run's fixed part (artifact.json, the lease, the
    merged tables, the completion index, the run record)."""
    from s3server import EndpointProxy

    from cache_schema.segments import SegmentStore
    from cache_schema.storage import location

    proxy = EndpointProxy(server.endpoint)
    env = {**os.environ, **proxy.env(server), "PYTHONPATH": str(REPO)}
    counted: dict[tuple[str, int], dict] = {}
    segments: dict[int, int] = {}
    try:
        for n in (sequences, 2 * sequences):
            run_root = f"{root}-{n}"
            size = [
                "experiment=demo",
                "finetune.enabled=false",
                f"paths.root={run_root}",
                "ray.address=null",
                f"dataset.kwargs.num_sequences={n}",
                f"dataset.kwargs.frames_per_sequence={frames}",
                "dataset.kwargs.test_fraction=0.25",
            ]
            for stage in ("decode", "extract"):
                proxy.counts.clear()
                done = subprocess.run(
                    [sys.executable, "-m", "pipeline", "run", f"stage={stage}", *size],
                    cwd=tmp,
                    env=env,
                    capture_output=True,
                    text=True,
                )
                if done.returncode != 0:
                    raise SystemExit(f"{stage} failed:\n{done.stderr[-3000:]}")
                counted[(stage, n)] = dict(proxy.counts)
            segments[n] = len(SegmentStore(location(run_root) / "segments").index())
    finally:
        proxy.stop()
    small, large = sequences, 2 * sequences
    print(f"\nrequests of decode, then extract at the demo's tap, through the CLI ({frames} frames per sequence)\n")
    print("| stage | segments | " + " | ".join(KINDS) + " | all |")
    print("|---|---|" + "---|" * (len(KINDS) + 1))
    for stage in ("decode", "extract"):
        for n in (small, large):
            counts = counted[(stage, n)]
            cells = [str(counts.get(k, 0)) for k in KINDS]
            print(f"| {stage} | {segments[n]} | " + " | ".join(cells) + f" | {sum(counts.values())} |")
        more = segments[large] - segments[small]
        extra = {k: counted[(stage, large)].get(k, 0) - counted[(stage, small)].get(k, 0) for k in KINDS}
        cells = [f"{extra[k] / more:.2f}" for k in KINDS]
        print(f"| {stage}, per added segment | 1 | " + " | ".join(cells) + f" | {sum(extra.values()) / more:.2f} |")


if __name__ == "__main__":
    main()
