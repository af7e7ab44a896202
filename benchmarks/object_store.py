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
  two sizes is the cost per added segment. `--no-stages` leaves this part out;
- the input side (`--no-inputs` leaves it out): requests and bytes per decoded segment when a
  source reads its sequences from the bucket (cache_schema/storage/inputs.py) against the same
  source on a local folder (read syscalls and bytes from /proc/self/io), for EgoDex (MP4 + HDF5)
  and HOT3D-Clips (one tar per clip), with the tests' own fixture writers; and the one-time
  staging of a backbone-sized folder onto node scratch (`storage.stage_tree`, GB/s through the
  loopback server) as a ratio to a local copy of the same folder, then its reuse by a later run.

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
    parser.add_argument("--no-inputs", action="store_true", help="skip the dataset and backbone input side")
    parser.add_argument("--episodes", type=int, default=4, help="episodes (clips) per source on the input side")
    parser.add_argument("--backbone-mb", type=float, default=512.0, help="size of the staged weights folder")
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
            if not args.no_inputs:
                input_requests(server, args.episodes, Path(tmp))
                backbone_staging(server, args.backbone_mb, Path(tmp))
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


def disk_io() -> tuple[int, int]:
    """(read syscalls, bytes read) of this process so far (/proc/self/io: page-cache reads too)."""
    fields = dict(line.split(": ") for line in Path("/proc/self/io").read_text().splitlines())
    return int(fields["syscr"]), int(fields["rchar"])


def input_requests(server, episodes: int, tmp: Path) -> None:
    """Each sequence read as decode_item reads it (frames, hands, intrinsics), from a local folder
    and from its upload (a bucket of its own, whose client goes through the counting proxy);
    requests and bytes per segment of `SEGMENT` frames."""
    from s3server import EndpointProxy

    from cache_schema.storage import forget_blocks, upload_tree

    SEGMENT = 17  # the paper's segment length (conf/dataset: segment.num_frames)
    frames = 3 * SEGMENT
    proxy = EndpointProxy(server.endpoint)
    old = os.environ["AWS_ENDPOINT_URL"]
    os.environ["AWS_ENDPOINT_URL"] = proxy.endpoint
    bucket = server.new_bucket()
    os.environ["VIDIHAND_CACHE"] = str(tmp / "probe-cache")
    rows = []
    try:
        for name, make, write in (
            ("EgoDex (MP4 + HDF5)", *_egodex(frames, episodes)),
            ("HOT3D-Clips (tar)", *_hot3d(frames, episodes, tmp)),
        ):
            data = tmp / f"in-{len(rows)}"
            write(data)
            url = f"s3://{bucket}/inputs-{len(rows)}"
            upload_tree(data, url)
            local, remote = make(str(data)), make(url)
            mark = len(proxy.log)
            infos = remote.sequences()
            plan = proxy.log[mark:]
            local_infos = local.sequences()
            segs = sum(i.num_frames // SEGMENT for i in infos)
            disk_before, mark = disk_io(), len(proxy.log)
            for info in local_infos:
                _read_item(local, info)
            disk_after = disk_io()
            for info in infos:
                forget_blocks()  # each item as a fresh worker reads it
                _read_item(remote, info)
            item = proxy.log[mark:]
            gets = [e for e in item if e[0] in ("GET", "ranged GET")]
            dataset_bytes = sum(p.stat().st_size for p in data.rglob("*") if p.is_file())
            rows.append(
                (
                    name,
                    segs,
                    dataset_bytes,
                    plan,
                    item,
                    gets,
                    disk_after[0] - disk_before[0],
                    disk_after[1] - disk_before[1],
                )
            )
    finally:
        os.environ["AWS_ENDPOINT_URL"] = old
        proxy.stop()
    print(f"\ninputs read item by item ({episodes} sequences of {frames} frames per source, segments of {SEGMENT})\n")
    print(
        "| source | segments | plan: requests (MB) | bucket: requests / segment | bucket: MB / segment "
        "| disk: read calls / segment | disk: MB / segment | dataset MB / segment |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, segs, size, plan, item, gets, calls, read in rows:
        plan_bytes = sum(e[2] for e in plan if e[0] in ("GET", "ranged GET"))
        print(
            f"| {name} | {segs} | {len(plan)} ({plan_bytes / 1e6:.2f} MB) | {len(item) / segs:.1f} | "
            f"{sum(e[2] for e in gets) / segs / 1e6:.3f} | {calls / segs:.1f} | {read / segs / 1e6:.3f} "
            f"| {size / segs / 1e6:.3f} |"
        )


def _read_item(source, info) -> None:
    for _ in source.read_frames(info):
        pass
    source.read_hands(info)
    source.intrinsics(info)


def _egodex(frames: int, episodes: int):
    from test_source_egodex import write_episode

    from vidihand.sources.egodex import EgoDexSource

    def write(data: Path) -> None:
        for i in range(episodes):
            write_episode(data / "part1" / "stack_cups", i, frames, i + 1, None)

    return EgoDexSource, write


def _hot3d(frames: int, episodes: int, tmp: Path):
    from test_source_hot3d import make_scene, write_clip

    from vidihand.hands.synthetic import write_synthetic_mano
    from vidihand.sources.hot3d import Hot3dClipsSource

    mano = write_synthetic_mano(tmp / "mano")

    def write(data: Path) -> None:
        for i in range(episodes):
            write_clip(data / "train_aria" / f"clip-{i:06d}.tar", make_scene(i, frames, mano))

    return (lambda root: Hot3dClipsSource(root, str(mano))), write


def backbone_staging(server, megabytes: float, tmp: Path) -> None:
    """A weights folder shaped like Wan2.1-VACE's (a few large files and small configs), staged
    onto scratch from the bucket (`stage_tree`: ranged GETs, SHA-256 as the bytes arrive) against
    `shutil.copytree` of the same folder on disk (page cache), then staged again (reused)."""
    import shutil

    from cache_schema.storage import stage_tree, storage_for, upload_tree

    folder = tmp / "weights"
    sizes = {
        "transformer/diffusion_pytorch_model.safetensors": 0.6,
        "vae/diffusion_pytorch_model.safetensors": 0.1,
        "text_encoder/model.safetensors": 0.3,
    }
    for rel, share in sizes.items():
        (folder / rel).parent.mkdir(parents=True, exist_ok=True)
        with open(folder / rel, "wb") as out:
            for _ in range(max(1, int(megabytes * share / 16))):
                out.write(os.urandom(16 << 20))
        (folder / rel).with_name("config.json").write_text("{}")
    (folder / "model_index.json").write_text("{}")
    total = sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())
    bucket = server.new_bucket()
    url = f"s3://{bucket}/weights"
    upload_tree(folder, url)
    start = time.perf_counter()
    shutil.copytree(folder, tmp / "weights-copy")
    local_rate = total / (time.perf_counter() - start) / 1e9
    os.environ["VIDIHAND_SCRATCH"] = str(tmp / "scratch")
    store = storage_for(f"s3://{bucket}")
    before = store.requests
    start = time.perf_counter()
    stage_tree(url)
    cold = time.perf_counter() - start
    cold_requests = store.requests - before
    before = store.requests
    start = time.perf_counter()
    stage_tree(url)
    warm = time.perf_counter() - start
    print(f"\nbackbone-shaped folder, {total / 1e9:.2f} GB in {len(list(folder.rglob('*.*')))} files\n")
    print("| copy onto this node | GB/s | ratio to a local copy | requests | seconds |\n|---|---|---|---|---|")
    print(f"| local copy (copytree, page cache) | {local_rate:.2f} | 1.00 | 0 | {total / local_rate / 1e9:.2f} |")
    print(
        f"| bucket -> scratch, first run (stage_tree) | {total / cold / 1e9:.2f} "
        f"| {total / cold / 1e9 / local_rate:.2f} | {cold_requests} | {cold:.2f} |"
    )
    print(f"| bucket -> scratch, later run (reused by ETag) | - | - | {store.requests - before} | {warm:.3f} |")


if __name__ == "__main__":
    main()
