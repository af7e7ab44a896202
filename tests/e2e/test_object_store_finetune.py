"""Fine-tuning on an object-store root (moto's S3 server on 127.0.0.1, tests/s3server.py): the demo
with fine-tuning on, up to extract, with `paths.root=s3://…` writes, byte for byte, the latents, the
checkpoints, loss logs and `vace.safetensors` of both phases, and the features extracted with the
fine-tuned branch, of the same run on a local folder, and its `result.json` holds the same numbers;
a finetune killed after a checkpoint resumes from the bucket to the uninterrupted run's bytes.

Each CLI run starts a private Ray (`ray.address=null`), whose workers inherit the test's loopback
endpoint and dummy credentials (as in tests/e2e/test_object_store_stages.py).
"""

from __future__ import annotations

import json

import pytest
from helpers import TINY_CLIPS, assert_same_run_bytes, ok, run_cli, run_tree_files

from cache_schema import artifact as art
from cache_schema.storage import location, storage_for

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

PHASES = ("joint", "mesh")
DEMO = [
    "experiment=demo",  # fine-tuning on: decode, encode, finetune (joint, then mesh), extract
    "ray.address=null",
    # TINY_CLIPS's three 5-frame sequences at 48x32: encode and fine-tune steps cost per pixel, and
    # what is compared here (the bucket's bytes with a disk's, a kill resumed from the bucket's
    # checkpoint) does not depend on the size (the demo's 17-frame 96x64 took twice as long)
    *TINY_CLIPS,
    # a 3-step schedule for extract (the demo's has 10): fewer passes of the backbone, same code path
    "extract.sampler.num_steps=3",
    "extract.taps=[L15_s2]",
    "decoder.tap=L15_s2",
    *(f"finetune.phases.{p}.{k}={v}" for p in PHASES for k, v in (("steps", 2), ("checkpoint_every", 1))),
]
# result.json fields that say when and where a phase ran, not what it learned
WHEN_AND_WHERE = ("seconds", "init_from")


def cli(*args, cwd):
    return run_cli(*args, cwd=cwd, timeout=1800)


def results(root) -> dict[str, dict]:
    return {p: json.loads((location(root) / "finetune" / p / "result.json").read_text()) for p in PHASES}


def without(body: dict, keys) -> dict:
    return {k: v for k, v in body.items() if k not in keys}


def test_the_demo_fine_tuned_on_a_bucket_killed_and_resumed_writes_the_bytes_of_a_local_run(s3_bucket, tmp_path):
    local = tmp_path / "local"
    remote = location(f"s3://{s3_bucket}/runs/demo")
    ok(cli("run", "stage=all", "stop_after=extract", *DEMO, f"paths.root={local}", cwd=tmp_path))

    # On the bucket the same command is killed right after the joint phase's step-1 checkpoint went
    # there (one driver for decode, encode and the kill: a second would cost another Ray start)
    killed = cli(
        "run", "stage=all", "stop_after=extract", *DEMO, "+faults.crash_at_step=1", f"paths.root={remote}", cwd=tmp_path
    )
    assert killed.returncode == 1 and "step 1" in killed.stderr, killed.stdout[-2000:] + killed.stderr[-2000:]
    bucket = storage_for(remote)
    assert bucket.read("finetune/joint/checkpoints/latest") == b"step_0000001"
    assert [json.loads(line)["step"] for line in bucket.read("finetune/joint/losses.jsonl").splitlines()] == [1]
    assert not bucket.exists("finetune/joint/vace.safetensors") and not bucket.exists("features/artifact.json")
    # and rerun: decode and encode are complete, finetune resumes from the bucket's checkpoint
    out = ok(cli("run", "stage=all", "stop_after=extract", *DEMO, f"paths.root={remote}", cwd=tmp_path))
    assert "finetune: phase mesh (mesh overlays) 2 steps" in out

    here, there = run_tree_files(local), run_tree_files(remote)
    assert_same_run_bytes(here, there)
    for name in ("latents", "features", *(f"finetune/{p}" for p in PHASES)):
        a, b = json.loads(here[f"{name}/artifact.json"]), json.loads(there[f"{name}/artifact.json"])
        assert a["provenance"] == b["provenance"], name  # provenance holds no location
    for key in (
        "latents/index.parquet",
        "latents/prompt_embedding.safetensors",
        "finetune/joint/vace.safetensors",
        "finetune/joint/losses.jsonl",  # step 1 from the killed run, step 2 from the rerun: the same lines
        "finetune/joint/checkpoints/step_0000002/optimizer.pt",
        "finetune/mesh/vace.safetensors",
        "finetune/mesh/checkpoints/latest",
        "features/index.parquet",
    ):
        assert key in there, key
    assert any(k.startswith("latents/latents.zarr/") and "/c/" in k for k in there)
    assert any(k.startswith("features/features.zarr/") and "/c/" in k for k in there)

    mine, theirs = results(local), results(remote)
    for phase in PHASES:
        assert without(theirs[phase], WHEN_AND_WHERE) == without(mine[phase], WHEN_AND_WHERE), phase
        assert theirs[phase]["vace_sha256"] == art.file_sha256(remote / "finetune" / phase / "vace.safetensors")
    assert theirs["joint"]["first_logged"]["step"] == 1  # the killed run's line, kept through the rerun
    assert theirs["mesh"]["init_from"] == str(remote / "finetune" / "joint" / "vace.safetensors")
    assert theirs["mesh"]["init_sha256"] == theirs["joint"]["vace_sha256"]
    # extract applied the bucket's fine-tuned mesh branch
    backbone = art.read_meta(remote / "features").provenance_inputs["backbone"]
    assert backbone["vace_checkpoint_sha256"] == theirs["mesh"]["vace_sha256"]

    status = ok(cli("status", *DEMO, f"paths.root={remote}", cwd=tmp_path))
    for stage in ("decode", "encode", "finetune", "extract"):
        assert any(line.startswith(stage) and " complete" in line for line in status.splitlines()), status
    assert "secret" not in status.lower() and "testing" not in status  # the dummy credentials


def test_encode_from_stored_targets_on_a_bucket_writes_the_bytes_of_a_local_run(s3_bucket, tmp_path):
    """`encode.targets=store`: render writes the overlay targets to the bucket and encode reads
    them back from there (instead of drawing them in memory); targets and latents are the bytes of
    the same run on a disk."""
    args = ["stage=all", "stop_after=encode", "encode.targets=store", *DEMO]
    local = tmp_path / "local"
    remote = location(f"s3://{s3_bucket}/runs/demo")
    for root in (local, remote):
        out = ok(cli("run", *args, f"paths.root={root}", cwd=tmp_path))
        assert "render:" in out and "encode:" in out, out
    here, there = run_tree_files(local), run_tree_files(remote)
    assert sorted(there) == sorted(here)
    assert any(k.startswith("targets/") and "/c/" in k for k in there)
    differ = sorted(k for k in here if here[k] != there[k] and not k.endswith("artifact.json"))
    assert differ == []
