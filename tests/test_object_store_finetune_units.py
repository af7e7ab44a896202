"""Fine-tuning's pieces on an object store (moto's S3 server on 127.0.0.1), in process: the loss log
staged on scratch and uploaded whole, a phase trained, killed and resumed in a bucket to the bytes of
a local run (its prompt, latents and checkpoints read there, its start an `s3://` VACE file), and
the config's checks of an `init_from` or `extract.vace_checkpoint` that names an object."""

from __future__ import annotations

import hashlib
import json

import pytest
import torch
from helpers import write_tuned_vace
from safetensors.torch import load, load_file
from test_finetune import one_thread, settings, write_latent_cache  # noqa: F401 (one_thread: autouse)

import stages  # noqa: F401 — registers the stages
from cache_schema.checkpoints import LATEST, STATE_FILE, VACE_FILE
from cache_schema.storage import ObjectPath, location, scratch_root, upload_tree
from pipeline.config import load_config
from pipeline.context import RunContext
from pipeline.identity import backbone_identity
from pipeline.stage import REGISTRY, PipelineError
from pipeline.trained import JsonLinesLog, TensorBoardLog
from vidihand.backbone import TINY_BACKBONE
from vidihand.finetune.loop import train_vace_phase
from vidihand.training.checkpoint import latest_checkpoint


def lines(loc) -> list[int]:
    return [json.loads(line)["step"] for line in loc.read_text().splitlines()] if loc.is_file() else []


def test_the_loss_log_on_a_bucket_is_uploaded_at_each_checkpoint_and_at_close_and_keeps_earlier_lines(
    s3_bucket, tmp_path, monkeypatch
):
    monkeypatch.setenv("VIDIHAND_SCRATCH", str(tmp_path / "scratch"))
    target = location(f"s3://{s3_bucket}/run/finetune/joint/losses.jsonl")
    log = JsonLinesLog(target)
    log.write(1, {"loss": 0.5})
    assert lines(target) == []  # staged on scratch: nothing can be appended to an object
    log.checkpointed(1)
    assert lines(target) == [1]
    log.write(2, {"loss": 0.4})
    assert lines(target) == [1]  # a kill now loses step 2, which the resumed run trains and logs again

    resumed = JsonLinesLog(target)  # the first log was never closed: killed after its checkpoint
    resumed.write(2, {"loss": 0.4})
    resumed.checkpointed(2)
    resumed.checkpointed(2)  # nothing new: no second PUT
    resumed.write(3, {"loss": 0.3})
    resumed.close()
    assert lines(target) == [1, 2, 3]
    assert target.read_text().splitlines()[0] == json.dumps({"step": 1, "loss": 0.5})
    staged = [p for p in scratch_root().iterdir() if p.name.startswith("append-")]
    assert len(staged) == 1  # the killed log's copy stays (as a killed process leaves it); the closed one's went

    local = tmp_path / "losses.jsonl"  # a local root: appended in place, as before
    disk = JsonLinesLog(local)
    disk.write(1, {"loss": 0.5})
    assert local.read_text() == json.dumps({"step": 1, "loss": 0.5}) + "\n"
    disk.checkpointed(1)
    disk.close()
    assert local.read_text() == json.dumps({"step": 1, "loss": 0.5}) + "\n"


def test_tensorboard_events_on_a_bucket_are_uploaded_at_each_checkpoint(s3_bucket, tmp_path, monkeypatch):
    """train_decoder's TensorBoard log on a store: the event file so far is uploaded whole after a
    checkpoint (a killed run keeps its events up to there) and again, complete, at close."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    monkeypatch.setenv("VIDIHAND_SCRATCH", str(tmp_path / "scratch"))
    folder = location(f"s3://{s3_bucket}/run/decoders/L15_s7/tensorboard")
    log = TensorBoardLog(folder)
    log.write(1, {"loss": 0.5})
    assert not folder.storage.list(folder.key)  # staged on scratch until a checkpoint
    log.checkpointed(1)

    def steps() -> list[int]:
        (name,) = folder.storage.list(folder.key)
        copy = tmp_path / "copy" / name.rpartition("/")[2]
        copy.parent.mkdir(exist_ok=True)
        copy.write_bytes(folder.storage.read(name))
        events = EventAccumulator(str(copy.parent))
        events.Reload()
        return [e.step for e in events.Scalars("loss")]

    assert steps() == [1]
    log.write(2, {"loss": 0.4})
    log.close()
    assert steps() == [1, 2]


def test_a_phase_in_a_bucket_starts_from_an_s3_file_and_resumes_there_to_the_bytes_of_a_local_run(
    s3_bucket, tmp_path, monkeypatch
):
    monkeypatch.setenv("VIDIHAND_SCRATCH", str(tmp_path / "scratch"))
    latents = write_latent_cache(tmp_path / "latents")
    bucket = location(f"s3://{s3_bucket}/run")
    upload_tree(latents, bucket / "latents")
    train_vace_phase(tmp_path / "start", TINY_BACKBONE, latents, settings(steps=2), "start")
    start_file = latest_checkpoint(tmp_path / "start") / VACE_FILE
    (bucket / "start.safetensors").upload(start_file)

    whole = train_vace_phase(
        tmp_path / "whole", TINY_BACKBONE, latents, settings(), "cfg", init_checkpoint=str(start_file)
    )
    out = bucket / "finetune" / "joint"
    common = dict(init_checkpoint=str(bucket / "start.safetensors"))
    cut = train_vace_phase(str(out), TINY_BACKBONE, str(bucket / "latents"), settings(), "cfg", stop_at=2, **common)
    assert cut["step"] == 2 and (out / "checkpoints" / LATEST).read_text() == "step_0000002"
    logged = []
    second = train_vace_phase(
        str(out), TINY_BACKBONE, str(bucket / "latents"), settings(), "cfg", log=lambda s, _: logged.append(s), **common
    )
    assert logged == [3, 4] and second["step"] == 4  # resumed from the bucket's step-2 checkpoint
    assert second["probe_start"] == whole["probe_start"] and second["losses"] == whole["losses"]
    folder = latest_checkpoint(out)
    assert isinstance(folder, ObjectPath) and json.loads((folder / STATE_FILE).read_text())["step"] == 4
    here = (latest_checkpoint(tmp_path / "whole") / VACE_FILE).read_bytes()
    assert (folder / VACE_FILE).read_bytes() == here  # the bytes of the run that was never killed
    assert sorted(load(here)) == sorted(load_file(str(start_file)))


def test_init_from_and_extract_s_vace_checkpoint_may_name_an_object(s3_bucket, tmp_path):
    bucket = location(f"s3://{s3_bucket}")
    data = b"not checked here: only found and hashed"
    (bucket / "elsewhere" / "joint.safetensors").write_bytes(data)
    url = f"s3://{s3_bucket}/elsewhere/joint.safetensors"
    base = ["experiment=demo", f"paths.root=s3://{s3_bucket}/run", "finetune.order=[mesh]"]
    finetune = REGISTRY["finetune"]

    ctx = RunContext(load_config([*base, f"finetune.phases.mesh.init_from={url}"]))
    init = finetune.init_checkpoint(ctx, "mesh")
    assert init == ObjectPath(url)
    from cache_schema import artifact as art

    assert art.file_sha256(init) == hashlib.sha256(data).hexdigest()
    missing = RunContext(load_config([*base, f"finetune.phases.mesh.init_from=s3://{s3_bucket}/no/x.safetensors"]))
    with pytest.raises(PipelineError, match=f"s3://{s3_bucket}/no/x.safetensors: no such file"):
        finetune.init_checkpoint(missing, "mesh")

    http = RunContext(load_config([*base, "finetune.phases.mesh.init_from=http://lab/joint.safetensors"]))
    with pytest.raises(PipelineError, match="init_from: http://lab/joint.safetensors: unsupported storage scheme"):
        finetune.init_checkpoint(http, "mesh")

    extract = REGISTRY["extract"]
    here = RunContext(load_config([*base, f"extract.vace_checkpoint={url}"]))
    assert extract.input_problems(here, frozenset({"extract"})) == []
    gone = RunContext(load_config([*base, f"extract.vace_checkpoint=s3://{s3_bucket}/gone.safetensors"]))
    assert "no such file" in extract.input_problems(gone, frozenset({"extract"}))[0]
    odd = RunContext(load_config([*base, "extract.vace_checkpoint=http://lab/x.safetensors"]))
    assert "unsupported storage scheme" in extract.input_problems(odd, frozenset({"extract"}))[0]


def test_the_backbone_applies_a_vace_file_from_a_bucket_as_from_a_disk(s3_bucket, tmp_path):
    from vidihand.backbone import build_backbone

    local = write_tuned_vace(tmp_path / "vace.safetensors")
    url = f"s3://{s3_bucket}/run/finetune/mesh/vace.safetensors"
    location(url).upload(local)
    on_disk = build_backbone(TINY_BACKBONE | {"vace_checkpoint": str(local)})
    in_bucket = build_backbone(TINY_BACKBONE | {"vace_checkpoint": url})
    assert in_bucket.vace_checkpoint_hash == on_disk.vace_checkpoint_hash
    a, b = on_disk.transformer.state_dict(), in_bucket.transformer.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    ident = backbone_identity(TINY_BACKBONE | {"vace_checkpoint": url})
    assert (
        ident["vace_checkpoint_sha256"]
        == backbone_identity(TINY_BACKBONE | {"vace_checkpoint": str(local)})["vace_checkpoint_sha256"]
    )
    with pytest.raises(PipelineError, match="does not exist"):
        backbone_identity(TINY_BACKBONE | {"vace_checkpoint": f"s3://{s3_bucket}/none.safetensors"})
