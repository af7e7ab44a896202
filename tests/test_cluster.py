"""Beyond one machine: decode on a two-node Ray cluster started on this machine, and `ray=local`
beside a running Ray (losing a node mid-stage: tests/e2e/test_lost_node.py)."""

from __future__ import annotations

import pytest
from helpers import last_run_record, run_cli, shared_ray_address, shared_ray_node_ids
from ray.cluster_utils import Cluster

from cache_schema.segments import SegmentStore
from vidihand.sources.clips import write_clip


@pytest.fixture
def two_node_cluster():
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    yield cluster
    cluster.shutdown()


def test_decode_on_a_two_node_cluster_uses_both_nodes(two_node_cluster, tmp_path):
    inputs = tmp_path / "clips"
    for i in range(6):
        write_clip(inputs / f"v{i}.mp4", 9 * 6, 160, 120, seed=i)
    root = tmp_path / "run"
    result = run_cli(
        "run",
        "stage=decode",
        "dataset=video",
        f"dataset.kwargs.inputs=[{inputs}]",
        "dataset.segment.num_frames=9",
        "dataset.preprocess.height=96",
        f"paths.root={root}",
        f"ray.address={two_node_cluster.address}",
    )
    assert result.returncode == 0, result.stderr
    record = last_run_record(root / "segments")
    nodes = {m["node_id"] for m in record["manifests"]}
    cluster_nodes = {n.node_id for n in two_node_cluster.list_all_nodes()}
    assert nodes == cluster_nodes and len(nodes) == 2
    assert len(SegmentStore(root / "segments").cameras()) == 6 * 6


def test_ray_local_starts_a_private_instance_beside_a_running_one(tmp_path):
    """`ray=local` (no `ray.address`) never joins a Ray already running here, even one RAY_ADDRESS names."""
    foreign_address, foreign_nodes = shared_ray_address(), shared_ray_node_ids()
    inputs = tmp_path / "clips"
    write_clip(inputs / "v.mp4", 9, 64, 48, seed=0)
    root = tmp_path / "run"
    result = run_cli(
        "run",
        "stage=decode",
        "dataset=video",
        f"dataset.kwargs.inputs=[{inputs}]",
        "dataset.segment.num_frames=9",
        "dataset.preprocess.height=48",
        f"paths.root={root}",
        "ray.address=null",
        env={"RAY_ADDRESS": foreign_address},
    )
    assert result.returncode == 0, result.stderr
    nodes = {m["node_id"] for m in last_run_record(root / "segments")["manifests"]}
    assert len(nodes) == 1 and not nodes & foreign_nodes
