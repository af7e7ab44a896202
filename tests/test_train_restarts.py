"""Training that outlives a lost worker (pipeline/restarts.py, Runtime.fit's FailureConfig) and the
wall-clock checkpoint cadence (`checkpoint_every_s`, vidihand/training/schedule.py)."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file
from test_loader import TAP, make_store

from cache_schema.checkpoints import MODEL_FILE
from pipeline import restarts, trained
from pipeline.config import load_config
from pipeline.context import RunContext
from pipeline.runtime import Runtime
from pipeline.settings import problems
from vidihand.hands.synthetic import write_synthetic_mano
from vidihand.training import schedule
from vidihand.training.checkpoint import latest_checkpoint


def test_fit_gives_ray_train_the_stages_max_failures(monkeypatch):
    import ray.train.torch

    seen = {}

    class Trainer:  # stands in for TorchTrainer: what fit() builds it with
        def __init__(self, loop, **kwargs):
            seen.update(kwargs)

        def fit(self):
            return "result"

    monkeypatch.setattr(ray.train.torch, "TorchTrainer", Trainer)
    rt = Runtime({})
    rt._started = True  # no Ray: the trainer is the stand-in
    assert rt.fit(lambda c: None, {}, 2, False, {"CPU": 1.0}, "/tmp/x", max_failures=3) == "result"
    assert seen["run_config"].failure_config.max_failures == 3
    assert seen["scaling_config"].num_workers == 2


class _Stage(trained.TrainedStage):
    name = "train_decoder"


def test_max_failures_comes_from_the_stage_and_a_tests_crash_at_step_turns_it_off():
    cfg = load_config([])
    assert cfg["train_decoder"]["max_failures"] == 2 and cfg["finetune"]["max_failures"] == 2
    assert _Stage().max_failures(RunContext(cfg)) == 2
    assert _Stage().max_failures(RunContext({"train_decoder": {"max_failures": 5}})) == 5
    # faults.crash_at_step stands for the whole run being killed: what its tests check is the rerun.
    assert _Stage().max_failures(RunContext({**cfg, "faults": {"crash_at_step": 3}})) == 0
    found = problems({"train_decoder": {"max_failures": -1}, "finetune": {"max_failures": "2"}})
    assert any("train_decoder.max_failures=-1 is out of range" in p for p in found)
    assert any("finetune.max_failures='2' is not an integer" in p for p in found)


def test_restarts_name_the_step_the_lost_node_and_the_new_world_size():
    attempts = [
        {"resumed_from": 0, "world_size": 2, "nodes": ["head", "n2"], "reached": 7},
        {"resumed_from": 5, "world_size": 2, "nodes": ["head", "n3"], "reached": 10},
    ]
    assert restarts.restarts(attempts) == [
        {"step": 5, "steps_redone_at_least": 2, "lost_nodes": ["n2"], "world_size": 2, "nodes": ["head", "n3"]}
    ]
    assert restarts.restarts(attempts[:1]) == []


def test_checkpoint_every_s_adds_a_checkpoint_once_the_time_has_passed(monkeypatch):
    now = [100.0]
    monkeypatch.setattr(schedule.time, "monotonic", lambda: now[0])
    cadence = schedule.Cadence(total=10, log_every=1, checkpoint_every=5, checkpoint_every_s=30.0)
    due = []
    for step, seconds in zip(range(1, 11), (10, 10, 15, 1, 1, 40, 1, 1, 1, 1)):
        now[0] += seconds
        if cadence.checkpoint(step):
            due.append(step)
    # step 3 ends 35 s in; step 5 by its step count (the clock restarts there); step 6 is 41 s after it.
    assert due == [3, 5, 6, 10]
    assert [s for s in range(1, 11) if schedule.Cadence(10, 1, 5).checkpoint(s)] == [5, 10]  # off: steps only


def test_checkpoint_every_s_is_not_provenance_and_must_be_positive():
    from stages.finetune import FinetuneStage
    from stages.train_decoder import TrainDecoderStage
    from vidihand.decoder.training import TrainSettings

    cfg = load_config([])
    assert cfg["decoder"]["train"]["checkpoint_every_s"] is None
    ctx = RunContext(load_config(["decoder.train.checkpoint_every_s=600"]))
    assert "checkpoint_every_s" not in TrainDecoderStage().provenance(ctx)["train"]
    phase = RunContext(load_config(["finetune.phases.joint.checkpoint_every_s=600"]))
    assert "checkpoint_every_s" not in FinetuneStage().provenance(phase, "joint")["settings"]
    base = dict(steps=3, batch_size=4, lr=1e-3, warmup_steps=1, checkpoint_every=3)
    assert TrainSettings.from_dict({**base, "checkpoint_every_s": 600}).checkpoint_every_s == 600
    for bad in (0, -5, "10", True):
        with pytest.raises(ValueError, match="checkpoint_every_s"):
            TrainSettings.from_dict({**base, "checkpoint_every_s": bad})


def _agree(rank: int, init: str, out: str) -> None:
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"file://{init}", rank=rank, world_size=2)
    try:
        flags = [schedule._any_rank(rank == 1), schedule._any_rank(False)]
        torch.save(flags, f"{out}.{rank}")
    finally:
        dist.destroy_process_group()


def test_ranks_agree_on_a_checkpoint_one_of_them_finds_due(tmp_path):
    torch.multiprocessing.spawn(_agree, args=(str(tmp_path / "init"), str(tmp_path / "flags")), nprocs=2)
    assert [torch.load(tmp_path / f"flags.{r}") for r in (0, 1)] == [[True, False], [True, False]]


def test_a_checkpoint_every_step_by_the_clock_trains_the_same_weights(tmp_path):
    from vidihand.decoder.training import TrainSettings, train_decoder

    make_store(tmp_path)
    write_synthetic_mano(tmp_path / "mano", seed=0)
    base = dict(steps=3, batch_size=4, lr=1e-3, warmup_steps=1, checkpoint_every=3, seed=0)
    decoder = {"preset": "tiny", "in_channels": 8, "max_grid_hw": [4, 4], "max_latent_frames": 4}
    weights = {}
    for name, every_s in (("steps", None), ("clock", 1e-9)):
        settings = TrainSettings.from_dict({**base, "checkpoint_every_s": every_s})
        out = tmp_path / name
        train_decoder(out, tmp_path / "features", tmp_path / "segments", tmp_path / "mano", TAP, decoder, settings, "c")
        weights[name] = load_file(str(latest_checkpoint(out) / MODEL_FILE))
    assert sorted(p.name for p in (tmp_path / "clock" / "checkpoints").glob("step_*")) == [
        "step_0000001",
        "step_0000002",
        "step_0000003",
    ]
    assert sorted(p.name for p in (tmp_path / "steps" / "checkpoints").glob("step_*")) == ["step_0000003"]
    assert all(torch.equal(weights["steps"][k], weights["clock"][k]) for k in weights["steps"])
