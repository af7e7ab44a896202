"""A cluster whose only shared place is a bucket: two Ray nodes on this machine (ray.cluster_utils),
each with its own scratch folder and so its own node-local feature cache, run the reduced demo
(fine-tuning off) on `paths.root=s3://…` (moto on 127.0.0.1) through decode, extract, train_decoder
(one Ray Train worker per node) and predict (one actor per node), with `data.cache_dir` relative:
under each node's scratch.

Each node is started with its own VIDIHAND_SCRATCH in the environment its raylet inherits (and so
its workers); the driver has a third one, which the pipeline does not send to the workers of a
cluster it joins. The raylets also inherit the loopback endpoint and the dummy credentials the
`s3_bucket` fixture set: the pipeline forwards only the endpoint to a joined cluster's workers.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import pytest
from helpers import REDUCED_DEMO, REPO, ok, run_cli
from ray.cluster_utils import Cluster

from cache_schema import features as feat
from cache_schema.node_cache import FILL_SUFFIX
from cache_schema.storage import location, storage_for

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

TAP = "L15_s7"  # the demo's tap (conf/backbone/tiny.yaml)
CACHE = "feature-cache"  # data.cache_dir, relative: a folder under each node's scratch
DEMO = [
    "experiment=demo",
    "finetune.enabled=false",
    "stop_after=predict",
    *[o for o in REDUCED_DEMO if not o.startswith("dataset.kwargs.test_fraction=")],
    "dataset.kwargs.test_fraction=0.5",  # two test segments: one predict item for each node's actor
    "extract.shard_segments=1",  # one shard object per segment: shards, and so downloads, per item
    "extract.num_actors=2",
    "train_decoder.num_workers=2",
    "predict.num_actors=2",
]
# Which worker saw which scratch folder: one task pinned to each node, from a driver whose own
# VIDIHAND_SCRATCH is another folder (a joined cluster's workers never inherit a driver's environment).
PROBE = """
import json, os, sys
import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

ray.init(address=sys.argv[1], log_to_driver=False)
scratch = ray.remote(num_cpus=0)(lambda: os.environ.get("VIDIHAND_SCRATCH"))
pinned = {n: scratch.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n, soft=False)) for n in sys.argv[2:]}
print(json.dumps({n: ray.get(task.remote()) for n, task in pinned.items()}))
"""


@contextmanager
def environment(**values: str):
    """`os.environ` with `values` while a Ray node starts (its raylet and workers inherit it), then as before."""
    before = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in before.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def run_records(root, artifact: str) -> list[dict]:
    store = storage_for(root / artifact)
    return [json.loads(store.read(k)) for k in sorted(store.list("runs")) if k.endswith(".json")]


def data_files(root, prefixes: tuple[str, ...]) -> dict[str, bytes]:
    """{key: bytes} of the data files under `prefixes` of a run tree on either storage; left out
    what records when and where a run ran, and local bookkeeping (as test_object_store_stages.files)."""
    store = storage_for(root)
    skip = ("/runs/", "/done/", "/.")
    return {
        k: store.read(k)
        for k in sorted(store.list())
        if k.startswith(prefixes)
        and not any(s in f"/{k}" for s in skip)
        and not k.endswith(("artifact.json", "failures.json", ".guard", ".lock"))
    }


def test_two_nodes_with_a_bucket_as_the_only_shared_place_keep_their_caches_and_match_a_local_run(s3_bucket, tmp_path):
    local = tmp_path / "local"
    remote = location(f"s3://{s3_bucket}/runs/demo")
    driver_scratch = tmp_path / "driver-scratch"
    local_run = run_cli("run", *DEMO, f"paths.root={local}", "ray.address=null", cwd=tmp_path)
    ok(local_run)

    scratch = {"head": tmp_path / "scratch-head", "worker": tmp_path / "scratch-worker"}
    with environment(VIDIHAND_SCRATCH=str(scratch["head"])):
        cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        with environment(VIDIHAND_SCRATCH=str(scratch["worker"])):
            worker = cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        folder_of = {cluster.head_node.node_id: scratch["head"], worker.node_id: scratch["worker"]}

        probe = subprocess.run(
            [sys.executable, "-c", PROBE, cluster.address, *folder_of],
            env=dict(os.environ, PYTHONPATH=str(REPO), VIDIHAND_SCRATCH=str(driver_scratch)),
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert probe.returncode == 0, probe.stderr[-3000:]
        assert json.loads(probe.stdout.splitlines()[-1]) == {n: str(f) for n, f in folder_of.items()}

        run = run_cli(
            "run",
            *DEMO,
            f"paths.root={remote}",
            f"ray.address={cluster.address}",
            f"data.cache_dir={CACHE}",
            cwd=tmp_path,
            env={"VIDIHAND_SCRATCH": str(driver_scratch)},
        )
        ok(run)
    finally:
        cluster.shutdown()

    # Both nodes ran items of each itemized stage.
    for artifact in ("segments", "features", f"predictions/{TAP}"):
        ran = {m["node_id"] for r in run_records(remote, artifact) for m in r["manifests"]}
        assert ran == set(folder_of), (artifact, ran)

    # Each node's cache is under its own scratch: whole shard objects, each filled once there and
    # verified against the object it copies; predict's actor on each node read through that node's cache.
    features_root = remote / "features"
    features = storage_for(features_root)
    shards = {k: features.stat(k) for k in features.list("features.zarr") if "/c/" in k}
    held = {}
    for node, folder in folder_of.items():
        (cache,) = (folder / CACHE).iterdir()  # one artifact root: one folder
        files = {str(p.relative_to(cache)): p for p in cache.rglob("*") if p.is_file() and not p.name.startswith(".")}
        copies = {k: p for k, p in files.items() if not k.endswith(FILL_SUFFIX)}
        assert copies and set(copies) <= set(shards), (node, sorted(files))
        assert set(files) == set(copies) | {k + FILL_SUFFIX for k in copies}  # one fill record per copy
        for key, path in copies.items():
            fill = json.loads(files[key + FILL_SUFFIX].read_text())
            assert path.read_bytes() == features.read(key) and fill["version"] == shards[key].version, key
        held[node] = set(copies)
    for record in run_records(remote, f"predictions/{TAP}"):
        for m in record["manifests"]:
            assert Path(m["node_cache"]["folder"]).parent == folder_of[m["node_id"]] / CACHE, m
            assert m["node_cache"]["downloads"] == 1, m  # its segment's shard, fetched once on its node
    # train_decoder's two workers (one per node) each filled their own node's cache with train shards:
    # every node holds more than predict's one shard
    assert all(len(keys) > 1 for keys in held.values()), held

    # What each node wrote locally stayed on it: the workers of a node see only its scratch (the
    # probe), each node staged its own copy of the MANO pair there and filled its own cache, and each
    # test segment's shard is cached only on the node whose predict actor read it.
    for node, folder in folder_of.items():
        assert {p.name for p in folder.iterdir()} <= {CACHE, "inputs", "trees", "items", "partial"}, sorted(
            folder.iterdir()
        )
        assert len(list(folder.glob("trees/*/hand_model/MANO_RIGHT.pkl"))) == 1, node  # storage.stage_tree
        assert not any(folder.glob("items/*")), node  # each item's fetched files removed after use
    index = {r["segment_id"]: r for r in feat.FeatureCache(remote / "features").index().to_pylist()}
    predicted = [(m["node_id"], m["item"]) for r in run_records(remote, f"predictions/{TAP}") for m in r["manifests"]]
    assert len(predicted) == 2
    for node, segment in predicted:
        row = index[segment]
        key = feat.FeatureCache(remote / "features").shard_path(row["grid"], TAP, row["row"]).relative_to(features_root)
        assert [n for n in folder_of if key in held[n]] == [node], (segment, key, held)
    assert not (driver_scratch / CACHE).exists()  # the driver read no features

    # The bytes of a single-node run on a disk without any cache: features, decoder weights, predictions.
    here = data_files(local, ("features/features.zarr", "predictions"))
    there = data_files(remote, ("features/features.zarr", "predictions"))
    assert sorted(there) == sorted(here)
    assert [k for k in here if here[k] != there[k]] == []
    weights = f"decoders/{TAP}/checkpoints/step_0000010/model.safetensors"
    assert storage_for(remote).read(weights) == (local / weights).read_bytes()
    assert f"predictions/{TAP}/hands.parquet" in there
