"""Feature reads from an S3 API against local disk, through the node-local cache, and request counts.

    python benchmarks/object_store.py [--shards 12] [--shard-mb 16] [--segments-per-shard 4] [--items 20000]

Starts moto's S3 server on 127.0.0.1 (tests/s3server.py; stopped at the end), writes `--shards`
shard files of `--shard-mb` MB to a bucket and to a local folder, and prints:

- read throughput of whole shards (GB/s) read in place on local disk, straight from the
  loopback S3 server, and through the node cache (`cache_schema/node_cache.py`) cold (every shard
  downloaded) and warm (every shard on the node's disk), each also as a ratio to local disk;
- requests per segment: the loader's with a cold and a warm node cache, and a status's
  (`CompletionIndex.load`) over `--items` completed items in records of 100, the first time (the
  index is built) and after.

Loopback numbers say nothing about a cloud's bandwidth or latency: read the ratios and the
request counts, not the GB/s. The local folder is read from the page cache after the write.
decode and extract run on an object-store root now (docs/object_storage.md), but their
requests per segment are not counted here yet.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the loopback server helper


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
    finally:
        server.stop()


if __name__ == "__main__":
    main()
