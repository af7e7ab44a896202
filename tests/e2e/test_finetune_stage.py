"""The finetune stage through the CLI, in one scenario of eleven commands: the upstream, a kill
after the first step and its resume (phases on their own resources), `status`, a rerun that does
nothing, extraction that applies the finished checkpoint and refuses a cache made with another,
an odd world size refused, a phase started from an external checkpoint, a missing one named.
(The in-process fine-tuning tests are tests/test_finetune.py.)"""

from __future__ import annotations

import json
import shutil

import pytest
from helpers import TINY_CLIPS, run_cli, with_overrides

from cache_schema import artifact as art
from cache_schema.checkpoints import STATE_FILE, VACE_FILE
from vidihand.training.checkpoint import latest_checkpoint

pytestmark = pytest.mark.e2e

SMALL = with_overrides(
    TINY_CLIPS,
    "extract.sampler.num_steps=3",
    "extract.taps=[L15_s2]",
    "finetune.phases.joint.steps=2",
    "finetune.phases.mesh.steps=2",
    "finetune.phases.joint.checkpoint_every=1",
    "finetune.phases.mesh.checkpoint_every=1",
)


def test_finetune_stage_resumes_after_a_kill_and_extract_applies_its_checkpoint(tmp_path):
    root = tmp_path / "run"
    args = [f"paths.root={root}", *SMALL, "finetune.phases.mesh.batch_size=2"]
    # The upstream in one driver (its Ray workers serve all three stages).
    done = run_cli("run", "stage=all", "stop_after=encode", *args, timeout=1200)
    assert done.returncode == 0, done.stdout + done.stderr[-3000:]
    refused = run_cli("run", "stage=extract", *args, timeout=1200)
    assert refused.returncode == 2 and "needs the output of stage 'finetune'" in refused.stderr

    killed = run_cli("run", "stage=finetune", *args, "+faults.crash_at_step=1", timeout=1200)
    assert killed.returncode != 0
    joint = root / "finetune" / "joint"
    assert json.loads((latest_checkpoint(joint) / STATE_FILE).read_text())["step"] == 1
    assert not (joint / VACE_FILE).exists()
    # Issue 15, point 2: phases on their own resources. The resumed run trains 1b (global batch 2)
    # on 2 workers after finishing 1a on 1: resources are not part of a phase's provenance, so a
    # later run on 1 worker each (1b by gradient accumulation) reuses both, and extract accepts them.
    two = [*args, "finetune.phase_workers.mesh=2"]
    resumed = run_cli("run", "stage=finetune", *two, timeout=1200)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr[-3000:]
    logged = [json.loads(line)["step"] for line in (joint / "losses.jsonl").read_text().splitlines()]
    assert logged == [1, 2]  # the resumed run logged step 2 only: it continued the count
    for phase in ("joint", "mesh"):
        result = json.loads((root / "finetune" / phase / "result.json").read_text())
        assert result["steps"] == 2 and result["parameters"] == {"trainable": 224_576, "frozen": 412_704}
    mesh = json.loads((root / "finetune" / "mesh" / "result.json").read_text())
    assert mesh["world_size"] == 2 and mesh["micro_batch"] == 1
    assert "world_size" not in art.read_meta(joint).provenance_inputs
    mesh_ckpt = root / "finetune" / "mesh" / VACE_FILE
    assert mesh["init_sha256"] == art.file_sha256(joint / VACE_FILE)
    assert art.read_meta(root / "finetune" / "mesh").provenance_inputs["init_sha256"] == art.file_sha256(
        joint / VACE_FILE
    )
    joint_meta = art.read_meta(joint).provenance
    assert "joint: complete" in run_cli("status", *args, timeout=1200).stdout
    again = run_cli("run", "stage=finetune", *args, timeout=1200)  # 1 worker each: nothing to redo
    assert again.returncode == 0, again.stdout + again.stderr[-3000:]
    assert "phase joint complete, skipped" in again.stdout and "phase mesh complete, skipped" in again.stdout
    assert art.read_meta(joint).provenance == joint_meta

    extracted = run_cli("run", "stage=extract", *args, timeout=1200)
    assert extracted.returncode == 0, extracted.stderr[-3000:]
    backbone = art.read_meta(root / "features").provenance_inputs["backbone"]
    assert backbone["vace_checkpoint_sha256"] == art.file_sha256(mesh_ckpt)

    other = run_cli("run", "stage=extract", f"extract.vace_checkpoint={joint / VACE_FILE}", *args, timeout=1200)
    assert other.returncode == 2
    assert "vace_checkpoint_sha256" in other.stderr and "force=true" in other.stderr

    odd = run_cli(
        "run",
        "stage=finetune",
        *args,
        "finetune.phase_workers.mesh=3",
        "finetune.phases.mesh.batch_size=2",
        timeout=1200,
    )
    assert odd.returncode == 2 and "finetune.phases.mesh.batch_size=2" in odd.stderr and "3 rank" in odd.stderr

    # 1b from an external 1a checkpoint: its hash is the provenance, the path is in result.json.
    external = tmp_path / "elsewhere" / "joint.safetensors"
    external.parent.mkdir()
    shutil.copyfile(joint / VACE_FILE, external)
    ext = [*args, "finetune.order=[mesh]", f"finetune.phases.mesh.init_from={external}", "force=true"]
    started = run_cli("run", "stage=finetune", *ext, timeout=1200)
    assert started.returncode == 0, started.stdout + started.stderr[-3000:]
    inputs = art.read_meta(root / "finetune" / "mesh").provenance_inputs
    assert inputs["init_sha256"] == art.file_sha256(external) and inputs["settings"]["init_from"] == "file"
    assert json.loads((root / "finetune" / "mesh" / "result.json").read_text())["init_from"] == str(external)
    missing = run_cli(
        "run",
        "stage=finetune",
        *args,
        "finetune.order=[mesh]",
        "finetune.phases.mesh.init_from=/no/x.safetensors",
        timeout=1200,
    )
    assert missing.returncode == 2 and "/no/x.safetensors: no such file" in missing.stderr
