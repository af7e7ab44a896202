"""The shared training component (vidihand/training/) and the trained-stage contract
(pipeline/trained.py, pipeline/faults.py), in-process and fast."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from cache_schema.checkpoints import CHECKPOINTS, LATEST, MODEL_FILE, OPTIM_FILE, STATE_FILE
from cache_schema.layout import DECODER
from pipeline import trained
from pipeline.context import RunContext
from pipeline.trained import TrainedStage, TrainingJob
from vidihand.decoder.training import TrainSettings
from vidihand.finetune.settings import PhaseSettings
from vidihand.training import (
    Cadence,
    checkpoint_step,
    latest_checkpoint,
    lr_scheduler,
    read_optimizer_payload,
    read_state,
    resume_point,
    write_checkpoint,
)

REPO = Path(__file__).resolve().parent.parent


def test_checkpoint_writer_leaves_whole_step_folders_and_the_latest_pointer(tmp_path):
    assert latest_checkpoint(tmp_path) is None and checkpoint_step(tmp_path) == 0
    weights = {"w": torch.arange(6.0).view(2, 3).t()}  # not contiguous: the writer makes it so
    for step in (2, 4):
        folder = write_checkpoint(
            tmp_path, step, MODEL_FILE, weights, {"optimizer": {"n": step}}, {"step": step, "b": 1, "a": 2}
        )
        assert folder == tmp_path / CHECKPOINTS / f"step_{step:07d}"
    assert sorted(p.name for p in (tmp_path / CHECKPOINTS).iterdir()) == [LATEST, "step_0000002", "step_0000004"]
    assert latest_checkpoint(tmp_path) == folder and checkpoint_step(tmp_path) == 4
    assert sorted(p.name for p in folder.iterdir()) == [MODEL_FILE, OPTIM_FILE, STATE_FILE]
    assert list(read_state(folder)) == ["step", "b", "a"]  # written as given, key order included
    assert read_optimizer_payload(folder) == {"optimizer": {"n": 4}}
    assert torch.equal(load_file(str(folder / MODEL_FILE))["w"], weights["w"])


def test_resume_point_refuses_a_checkpoint_of_another_config(tmp_path):
    assert resume_point(tmp_path, "abc", "training", "use another output folder") is None
    write_checkpoint(tmp_path, 3, MODEL_FILE, {}, {}, {"step": 3, "config_hash": "abc"})
    folder, state = resume_point(tmp_path, "abc", "training", "use another output folder")
    assert folder.name == "step_0000003" and state["step"] == 3
    with pytest.raises(ValueError, match="another fine-tune config .*use another paths.root or force=true"):
        resume_point(tmp_path, "xyz", "fine-tune", "use another paths.root")


def test_settings_defaults_are_pinned_and_unknown_keys_are_named():
    # The fine-tune settings are part of every phase's provenance: these values must not move.
    assert PhaseSettings().to_dict() == {
        "kind": "skeleton",
        "steps": 25000,
        "batch_size": 1,
        "grad_accum": None,
        "micro_batch": None,
        "lr": 1e-4,
        "weight_decay": 0.01,
        "warmup_steps": 500,
        "min_lr_ratio": 0.0,
        "grad_clip": 1.0,
        "checkpoint_every": 500,
        "checkpoint_every_s": None,  # CADENCE_ONLY: left out of the provenance (stages/finetune.py)
        "log_every": 10,
        "seed": 0,
        "split": "train",
        "datasets": None,
        "dataset_weights": None,
        "timestep_scheme": "shifted_grid",
        "shift": 5.0,
        "loss_weighting": "wan",
        "init_from": None,
    }
    assert TrainSettings().to_dict() == {
        "steps": 30000,
        "batch_size": 16,
        "grad_accum": None,
        "micro_batch": None,
        "lr": 2e-4,
        "weight_decay": 0.01,
        "warmup_steps": 200,
        "min_lr_ratio": 0.0,
        "grad_clip": 1.0,
        "checkpoint_every": 1000,
        "checkpoint_every_s": None,
        "log_every": 50,
        "seed": 0,
        "split": "train",
        "dataset_weights": None,
        "loader_workers": 0,
        "losses": {},
    }
    with pytest.raises(ValueError, match=r"unknown training settings \['stepz'\]"):
        TrainSettings.from_dict({"stepz": 1})
    with pytest.raises(ValueError, match=r"unknown fine-tune phase settings \['loader_workers'\]"):
        PhaseSettings.from_dict({"loader_workers": 1})
    assert TrainSettings.from_dict({"steps": 7, "losses": {"disable": ["acc"]}}).steps == 7


def test_cadence_and_schedule():
    cadence = Cadence(total=7, log_every=3, checkpoint_every=5)
    assert [s for s in range(1, 8) if cadence.log(s)] == [3, 6, 7]
    assert [s for s in range(1, 8) if cadence.checkpoint(s)] == [5, 7]
    assert [s for s in range(1, 8) if cadence.checkpoint(s, stop_at=2)] == [2, 5, 7]
    assert [s for s in range(1, 8) if Cadence(7, 3, 5, log_first=True).log(s)] == [1, 3, 6, 7]
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    scheduler = lr_scheduler(optimizer, TrainSettings(steps=10, warmup_steps=2))
    assert scheduler.get_last_lr() == [0.5]  # warmup: (0 + 1) / 2
    assert scheduler.state_dict()["lr_lambdas"] == [None]  # a function: nothing of it in optimizer.pt


def test_crash_at_step_dies_like_kill_9_at_that_step_only():
    code = (
        "from pipeline.faults import crash_at_step\n"
        "f = crash_at_step(2); f(1); print('alive', flush=True); f(2); print('after')"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert done.returncode == 137 and done.stdout == "alive\n"


def test_the_library_reads_no_fault_switch_from_the_environment():
    for path in (REPO / "vidihand").rglob("*.py"):
        text = path.read_text()
        assert "VIDIHAND_CRASH" not in text and "os._exit" not in text, path


class _Stage(TrainedStage):
    name = "toy_train"


def test_failure_message_names_the_folder_the_step_kept_and_the_resume_command(tmp_path, monkeypatch):
    out = tmp_path / "decoders" / "L15_s2"
    job = TrainingJob(out, DECODER, {}, {}, 1, False, {"CPU": 1.0}, 1, "toy")
    overrides = ["ray.address=127.0.0.1:1", "stage=toy_train", "+faults.crash_at_step=4", "extract.taps=[a,b]"]
    monkeypatch.setattr(trained, "_job_overrides", lambda: overrides)
    error = RuntimeError("Training failed.\nworker died")
    assert "no checkpoint was written yet" in _Stage().failure_message(RunContext({}), job, error)
    write_checkpoint(out, 4, MODEL_FILE, {}, {}, {"step": 4})
    message = _Stage().failure_message(RunContext({}), job, error)
    assert "\n" not in message and "(RuntimeError: worker died)" in message
    assert f"The artifact {out} " in message and "up to step 4" in message
    assert message.endswith(
        "Resume with: python -m pipeline run stage=toy_train ray.address=127.0.0.1:1 'extract.taps=[a,b]'"
    )
    monkeypatch.setattr(trained, "_job_overrides", lambda: None)
    assert (
        _Stage().resume_command(RunContext({}))
        == "python -m pipeline run stage=toy_train (with the same overrides as this run)"
    )


def test_after_checkpoint_is_a_crash_only_when_the_config_asks():
    assert _Stage().after_checkpoint(RunContext({})) is trained._carry_on
    assert _Stage().after_checkpoint(RunContext({"faults": {"crash_at_step": 3}})) is not trained._carry_on


def test_rewriting_a_step_killed_midway_keeps_the_old_checkpoint(tmp_path, monkeypatch):
    weights = {"w": torch.ones(2)}
    write_checkpoint(tmp_path, 2, MODEL_FILE, weights, {"n": 1}, {"step": 2, "version": "old"})
    real_replace = os.replace

    def killed(src, dst):  # the kill lands between removing the old folder and renaming the new in
        if Path(dst).name == "step_0000002":
            raise KeyboardInterrupt
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        write_checkpoint(tmp_path, 2, MODEL_FILE, weights, {"n": 2}, {"step": 2, "version": "new"})
    monkeypatch.setattr(os, "replace", real_replace)
    folder = latest_checkpoint(tmp_path)
    assert folder is not None and read_state(folder)["version"] == "old" and checkpoint_step(tmp_path) == 2
