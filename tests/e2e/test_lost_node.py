"""Losing a node mid-stage: decode and extract on a three-node Ray cluster started on this
machine, a worker node removed while one of its items is in flight, finish on the others and
write the bytes of an uninterrupted run."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import REPO, last_run_record, run_cli
from ray.cluster_utils import Cluster

from vidihand.sources.clips import write_clip


def cli_process(*args: str) -> subprocess.Popen:
    """`python -m pipeline ARGS` in the background (helpers.run_cli waits; this test cannot)."""
    env = dict(os.environ, PYTHONPATH=str(REPO), RAY_DISABLE_DOCKER_CPU_WARNING="1")
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline", *args], cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )


def lose_node_mid_stage(cluster, node, args: list[str], marker: Path) -> subprocess.CompletedProcess:
    """Run a stage whose items stall on `node` (faults.stall_on_node), remove that node as soon as
    one of them is in flight there, and let the stage finish on what is left."""
    proc = cli_process(*args, f"+faults.stall_on_node={node.node_id}", f"+faults.stall_marker={marker}")
    deadline = time.time() + 1200  # a hang guard only
    while not marker.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.time() < deadline, "no item ever reached the node to be lost"
        time.sleep(0.2)
    cluster.remove_node(node, allow_graceful=False)
    out, err = proc.communicate(timeout=1200)
    return subprocess.CompletedProcess(args, proc.returncode, out.decode(), err.decode())


def artifact_bytes(root: Path, skip=("runs", "done", ".lock", ".lock.guard", "artifact.json")) -> dict:
    """Every data file of an artifact (relative path -> bytes), records and locks aside."""
    return {
        str(p.relative_to(root)): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.relative_to(root).parts[0] not in skip and not p.name.startswith(".")
    }


# The long scenario tier (about 95 s): make test keeps the two-node decode of tests/test_cluster.py
# and the resubmission rules of tests/test_runtime.py (a crash on a live node, a replaced actor).
@pytest.mark.e2e
def test_losing_a_node_mid_decode_and_mid_extract_finishes_on_the_others_with_equal_bytes(tmp_path):
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    try:
        worker = cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        inputs = tmp_path / "clips"
        for i in range(4):
            write_clip(inputs / f"v{i}.mp4", 9 * 3, 96, 64, seed=i)
        common = [
            "dataset=video",
            f"dataset.kwargs.inputs=[{inputs}]",
            "dataset.segment.num_frames=5",
            "dataset.preprocess.height=32",
            "decode.max_segments_per_item=1",
            "extract.taps=[L3_s1]",
            "extract.sampler.num_steps=2",
            "finetune.enabled=false",
            f"ray.address={cluster.address}",
        ]
        lost = tmp_path / "lost"
        decode = lose_node_mid_stage(
            cluster, worker, ["run", "stage=decode", f"paths.root={lost}", *common], tmp_path / "m1"
        )
        assert decode.returncode == 0, decode.stderr
        record = last_run_record(lost / "segments")
        # The record names both nodes (Ray may not have marked the lost one dead yet: its health
        # check takes ~15 s) and the items that ran there again, with why.
        assert {n["node_id"] for n in record["nodes"]} == {n.node_id for n in cluster.list_all_nodes()} | {
            worker.node_id
        }
        retried = [m for m in record["manifests"] if m.get("attempts", 1) > 1]
        assert retried and all(d["kind"] == "node" for m in retried for d in m["deaths"])

        # The same decode, never interrupted (on the head alone now), wrote the same bytes.
        clean = tmp_path / "clean"
        assert run_cli("run", "stage=decode", f"paths.root={clean}", *common).returncode == 0
        assert artifact_bytes(lost / "segments") == artifact_bytes(clean / "segments")

        # Extract runs on an actor pool: lose a second worker node while one of its actors is busy.
        second = cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        extract = lose_node_mid_stage(
            cluster,
            second,
            ["run", "stage=extract", f"paths.root={lost}", "extract.num_actors=2", *common],
            tmp_path / "m2",
        )
        assert extract.returncode == 0, extract.stderr
        record = last_run_record(lost / "features")
        assert second.node_id in {n["node_id"] for n in record["nodes"]}
        assert any(m.get("attempts", 1) > 1 for m in record["manifests"])
        assert run_cli("run", "stage=extract", f"paths.root={clean}", "extract.num_actors=1", *common).returncode == 0
        assert artifact_bytes(lost / "features") == artifact_bytes(clean / "features")
    finally:
        cluster.shutdown()
