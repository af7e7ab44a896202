"""A lost node in the middle of training (issue 34): `train_decoder` on two Ray Train workers, one on
each node of a two-node cluster on this machine; the second node's raylet is killed after the first
checkpoint and a replacement node joins (a preempted spot node coming back). Ray Train restarts the
worker group (`train_decoder.max_failures`), the loop resumes from its last checkpoint in the same
driver, the stage finishes without a rerun, and its weights equal an uninterrupted run's up to
float summation order (as tests/test_global_batch.py compares).

Then, on the same cluster, the elastic case (`train_decoder.num_workers=[1,2]`): the replacement is
killed the same way and nothing comes back; the phase goes on on the head's one worker with the
same global batch (the accumulation recomputed from the fixed micro-batch) and still trains the
uninterrupted two-worker run's weights. And a fine-tune phase (Stage 1a at tiny scale) losing a node the same
way restarts from its own checkpoint to the uninterrupted run's VACE branch."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import REPO, SMALL_RUN, TINY_CLIPS, run_cli, with_overrides
from ray.cluster_utils import Cluster
from safetensors.torch import load_file

from vidihand.training.checkpoint import latest_checkpoint

pytestmark = pytest.mark.e2e

SMALL = with_overrides(
    SMALL_RUN,
    "extract.taps=[L15_s2]",
    "decoder.tap=L15_s2",
    "decoder.train.steps=6",
    "decoder.train.checkpoint_every=2",
    # the micro-batch fixed, the accumulation derived: a resize keeps every forward pass's segments
    # (the loss is a masked mean per micro-batch, so a micro-batch of 2 where two of 1 were weighs the
    # hands differently: 3.6e-4 off after the 4 steps, against the 5e-5 of summation order)
    "decoder.train.micro_batch=1",
)
TRAIN = ["stage=train_decoder", "train_decoder.num_workers=2"]
KILL_AFTER = 2  # the first checkpoint


def decoder(root: Path) -> Path:
    return root / "decoders" / "L15_s2"


def add_node(cluster: Cluster, tries: int = 3):
    """A node of one CPU; started again when it did not register in time (a loaded machine)."""
    for attempt in range(tries):
        try:
            node = cluster.add_node(num_cpus=1)
            cluster.wait_for_nodes()
            return node
        except Exception:  # noqa: BLE001 — "The current node timed out during startup"
            if attempt == tries - 1:
                raise


def train_losing(
    cluster: Cluster, lost: Path, node, args: list[str], replace: bool, folder=decoder, steps: int = 6
) -> tuple[dict, float, object]:
    """Train `lost` with `args`, stalled after the first checkpoint; then remove `node` (a
    replacement joining first when `replace`); returns the one restart in the run record of the
    phase's folder (`folder(root)`), the seconds from the kill to the end, and the replacement (None)."""
    marker = lost / "stalled"
    env = dict(os.environ, PYTHONPATH=str(REPO), RAY_DISABLE_DOCKER_CPU_WARNING="1")
    args = [*args, f"paths.root={lost}", f"+faults.stall_at_step={KILL_AFTER}", f"+faults.stall_marker={marker}"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline", "run", *args],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    deadline = time.time() + 1200  # a hang guard only
    while not marker.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.time() < deadline, "training never reached its first checkpoint"
        time.sleep(0.2)
    # The replacement joins first (as a warm spare would): both workers are placed by now, and
    # a busy machine may take long to start a node, which Ray gives 30 s to register.
    replacement = add_node(cluster) if replace else None
    killed_at = time.time()
    cluster.remove_node(node, allow_graceful=False)  # its raylet and workers, as a lost node
    out, err = proc.communicate(timeout=1800)
    recovered_s = time.time() - killed_at
    assert proc.returncode == 0, err.decode()[-4000:]
    [record] = [json.loads(p.read_text()) for p in (folder(lost) / "runs").glob("*.json")]
    [restart] = record["restarts"]
    assert json.loads((folder(lost) / "result.json").read_text())["steps"] == steps
    return restart, recovered_s, replacement


def largest_difference(straight: Path, lost: Path) -> float:
    a = load_file(str(latest_checkpoint(decoder(straight)) / "model.safetensors"))
    b = load_file(str(latest_checkpoint(decoder(lost)) / "model.safetensors"))
    assert a.keys() == b.keys()
    return max(float((a[k] - b[k]).abs().max()) for k in a)


@pytest.fixture
def two_nodes():
    """(the cluster, its second node, the override joining it): a head and one more node, one
    worker's room each; no dashboard (its fixed port may be taken by another Ray here)."""
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    try:
        yield cluster, add_node(cluster), [f"ray.address={cluster.address}"]
    finally:
        cluster.shutdown()


def upstream_copies(tmp_path: Path, up_to: str, config: list[str], on: list[str], names) -> list[Path]:
    """The run's upstream (`stage=all` up to stage `up_to`) built once on the cluster, one copy per name."""
    base = tmp_path / "base"
    built = run_cli("run", "stage=all", f"stop_after={up_to}", f"paths.root={base}", *config, *on, timeout=1800)
    assert built.returncode == 0, built.stderr[-3000:]
    copies = [tmp_path / name for name in names]
    for copy in copies:
        shutil.copytree(base, copy)
    return copies


def test_a_lost_node_mid_training_restarts_from_the_last_checkpoint_without_a_rerun(tmp_path, two_nodes):
    cluster, second, on = two_nodes
    straight, lost, shrunk = upstream_copies(tmp_path, "extract", SMALL, on, ("straight", "lost", "shrunk"))
    done = run_cli("run", *TRAIN, f"paths.root={straight}", *SMALL, *on, timeout=1800)
    assert done.returncode == 0, done.stderr[-3000:]
    assert not (decoder(straight) / "runs").exists()  # an uninterrupted fit writes no record

    restart, recovered_s, replacement = train_losing(cluster, lost, second, [*TRAIN, *SMALL, *on], True)
    assert restart["step"] == KILL_AFTER and restart["world_size"] == 2 and restart["change"] == "restart"
    assert restart["lost_nodes"] == [second.node_id] and replacement.node_id in restart["nodes"]
    largest = largest_difference(straight, lost)
    print(
        f"lost node after step {KILL_AFTER}: restart {restart}, finished {recovered_s:.0f} s after the kill, "
        f"largest weight difference to the uninterrupted run {largest:.3e}"
    )
    assert largest < 5e-5, largest

    # Elastic: the replacement is lost too and nothing comes back; one worker finishes the phase.
    elastic = [*with_overrides(TRAIN, "train_decoder.num_workers=[1,2]"), *SMALL, *on]
    shrink, recovered_s, _ = train_losing(cluster, shrunk, replacement, elastic, False)
    assert (shrink["step"], shrink["change"], shrink["world_size_before"], shrink["world_size"]) == (
        KILL_AFTER, "shrink", 2, 1,
    )  # fmt: skip
    assert shrink["lost_nodes"] == [replacement.node_id] and shrink["nodes"] == [cluster.head_node.node_id]
    # The same global batch of 2: one worker accumulates two micro-batches of 1 where each of two took one.
    assert (shrink["grad_accum"], shrink["micro_batch"]) == (2, 1)
    assert json.loads((decoder(shrunk) / "result.json").read_text())["world_size"] == 1
    largest = largest_difference(straight, shrunk)
    print(
        f"elastic, node lost after step {KILL_AFTER} and not back: {shrink}, finished {recovered_s:.0f} s after "
        f"the kill, largest weight difference to the uninterrupted two-worker run {largest:.3e}"
    )
    assert largest < 5e-5, largest


# Stage 1a alone at the fine-tune tests' size, 2 workers on a global batch of 2 (micro-batch 1).
FINETUNE = with_overrides(
    TINY_CLIPS,
    "finetune.order=[joint]",
    "finetune.phase_workers.joint=2",
    "finetune.phases.joint.steps=4",
    "finetune.phases.joint.batch_size=2",
    "finetune.phases.joint.micro_batch=1",
    f"finetune.phases.joint.checkpoint_every={KILL_AFTER}",
)


def joint(root: Path) -> Path:
    return root / "finetune" / "joint"


def test_a_lost_node_mid_finetune_restarts_the_phase_from_its_checkpoint_without_a_rerun(tmp_path, two_nodes):
    """The same for a fine-tune phase (Stage 1a at tiny scale): the phase restarts from its last
    checkpoint in the same driver and its VACE branch equals an uninterrupted run's."""
    cluster, second, on = two_nodes
    straight, lost = upstream_copies(tmp_path, "encode", FINETUNE, on, ("straight", "lost"))
    done = run_cli("run", "stage=finetune", f"paths.root={straight}", *FINETUNE, *on, timeout=1800)
    assert done.returncode == 0, done.stderr[-3000:]
    assert not (joint(straight) / "runs").exists()

    args = ["stage=finetune", *FINETUNE, *on]
    restart, recovered_s, replacement = train_losing(cluster, lost, second, args, True, folder=joint, steps=4)
    assert restart["step"] == KILL_AFTER and restart["world_size"] == 2 and restart["change"] == "restart"
    assert restart["lost_nodes"] == [second.node_id] and replacement.node_id in restart["nodes"]
    a = load_file(str(joint(straight) / "vace.safetensors"))
    b = load_file(str(joint(lost) / "vace.safetensors"))
    assert a.keys() == b.keys() and a
    largest = max(float((a[k] - b[k]).abs().max()) for k in a)
    print(
        f"finetune: lost node after step {KILL_AFTER}: restart {restart}, finished {recovered_s:.0f} s after "
        f"the kill, largest VACE weight difference to the uninterrupted run {largest:.3e}"
    )
    assert largest < 5e-5, largest
