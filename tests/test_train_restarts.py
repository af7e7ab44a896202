"""Training that outlives a lost worker (pipeline/restarts.py, Runtime.fit's FailureConfig) and the
wall-clock checkpoint cadence (`checkpoint_every_s`, vidihand/training/schedule.py)."""

from __future__ import annotations

import os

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


def test_fit_turns_ray_trains_preemption_watcher_off_unless_the_environment_sets_it(monkeypatch):
    """Ray Train reads the switch from the driver's environment (and passes it to its controller)
    when fit() runs: unset, fit sets it to 0; an operator's own value is kept."""
    import ray.train.torch

    from pipeline.runtime import PREEMPTION_WATCHER_ENV

    seen = []

    class Trainer:
        def __init__(self, loop, **kwargs):
            pass

        def fit(self):
            seen.append(os.environ.get(PREEMPTION_WATCHER_ENV))
            return "result"

    monkeypatch.setattr(ray.train.torch, "TorchTrainer", Trainer)
    rt = Runtime({})
    rt._started = True
    monkeypatch.delenv(PREEMPTION_WATCHER_ENV, raising=False)
    rt.fit(lambda c: None, {}, 1, False, {"CPU": 1.0}, "/tmp/x")
    monkeypatch.setenv(PREEMPTION_WATCHER_ENV, "1")
    rt.fit(lambda c: None, {}, 1, False, {"CPU": 1.0}, "/tmp/x")
    assert seen == ["0", "1"]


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
        {
            "step": 5,
            "steps_redone_at_least": 2,
            "lost_nodes": ["n2"],
            "world_size": 2,
            "world_size_before": 2,
            "change": "restart",
            "nodes": ["head", "n3"],
        }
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


# --------------------------------------------------------------------------- elastic ranges


def test_a_resize_keeps_the_global_batch_and_only_sizes_that_divide_it_are_used():
    from vidihand.training.batching import batch_plan, largest_usable, usable_world_sizes

    assert usable_world_sizes(16, 1, 8) == [1, 2, 4, 8]
    assert usable_world_sizes(32, 16, 32, micro_batch=1) == [16, 32]  # the paper's Stage 1a on 16 to 32 GPUs
    assert usable_world_sizes(16, 1, 8, grad_accum=4) == [1, 2, 4]  # 8 x 4 = 32 parts of 16: none
    for world in usable_world_sizes(32, 1, 32, micro_batch=1):  # each resize: accumulation recomputed
        plan = batch_plan(32, world, micro_batch=1)
        assert plan.world_size * plan.grad_accum * plan.micro_batch == 32 and plan.micro_batch == 1
    for world in usable_world_sizes(16, 1, 8):  # no micro_batch given: accumulation 1, micro-batch recomputed
        assert batch_plan(16, world).micro_batch * world == 16
    # Room for 31 GPUs runs on 16, room for 3 on 2; room below the smallest size runs nothing (Ray waits).
    assert [largest_usable([16, 32], 31), largest_usable([1, 2, 4], 3), largest_usable([2, 4], 1)] == [16, 2, 0]


def test_an_elastic_range_cuts_short_batches_alike_on_every_size_it_may_run_on():
    from vidihand.data.sampler import GridBatchSampler
    from vidihand.training.batching import MicroBatchSampler, batch_plan, usable_world_sizes

    inner = GridBatchSampler(["a"] * 7 + ["b"] * 5, ["g"] * 12, 4, seed=3, rank=0, world_size=1, drop_last=False)
    sizes = usable_world_sizes(4, 1, 4)
    steps = {}
    for world in sizes:  # every rank's micro-batches of each step, joined: the step's segments
        plan = batch_plan(4, world, elastic_sizes=sizes)
        ranks = [MicroBatchSampler(inner, plan, r).step_batches(0) for r in range(world)]
        steps[world] = [[p for r in ranks for p in sum(r[s], [])] for s in range(len(ranks[0]))]
    assert sizes == [1, 2, 4] and steps[1] == steps[2] == steps[4]
    # A fixed single worker keeps the tails (3 of a, 1 of b) that 4 workers cannot split: two steps more.
    assert len(MicroBatchSampler(inner, batch_plan(4, 1), 0).step_batches(0)) == len(steps[1]) + 2


def test_ray_trains_elastic_policy_is_rounded_down_to_a_dividing_size():
    from ray.train import ScalingConfig

    from pipeline.elastic import DividingPolicy

    policy = DividingPolicy(ScalingConfig(num_workers=(1, 4), resources_per_worker={"CPU": 1.0}), [1, 2, 4])
    room = {"head": {"CPU": 2.0}, "n2": {"CPU": 1.5}}  # three workers' room: 3 does not divide the batch
    assert policy._count_possible_workers(room) == 2
    assert policy._count_possible_workers(room | {"n3": {"CPU": 1.0}}) == 4
    assert policy._count_possible_workers({"head": {"CPU": 0.5}}) == 0


def test_fit_gives_ray_train_an_elastic_range_and_the_dividing_policy(monkeypatch):
    import ray.train.torch

    from pipeline.elastic import DividingPolicy

    seen = {}

    class Trainer:  # stands in for TorchTrainer; fit() hands its controller Ray's own elastic policy
        def __init__(self, loop, **kwargs):
            self.scaling_config = kwargs["scaling_config"]
            seen.update(kwargs)

        def _initialize_and_run_controller(self, **kwargs):
            seen["policy"] = kwargs["scaling_policy"]
            return "result"

        def fit(self):
            return self._initialize_and_run_controller(scaling_policy="ray's elastic policy")

    monkeypatch.setattr(ray.train.torch, "TorchTrainer", Trainer)
    rt = Runtime({})
    rt._started = True
    assert rt.fit(lambda c: None, {}, (1, 4), False, {"CPU": 1.0}, "/tmp/x", 2, world_sizes=[1, 2, 4]) == "result"
    assert seen["scaling_config"].num_workers == (1, 4) and seen["scaling_config"].elasticity_enabled
    assert isinstance(seen["policy"], DividingPolicy) and seen["policy"].sizes == [1, 2, 4]
    assert seen["run_config"].failure_config.max_failures == 2
    monkeypatch.setenv("RAY_TRAIN_V2_ENABLED", "0")  # Ray Train V1 has no elastic training: said, not ignored
    with pytest.raises(RuntimeError, match="elastic worker range needs Ray Train V2"):
        rt.fit(lambda c: None, {}, (1, 4), False, {"CPU": 1.0}, "/tmp/x", 2, world_sizes=[1, 2, 4])


def test_an_elastic_range_is_refused_when_an_end_does_not_divide_the_global_batch():
    train = {"decoder": {"train": {"batch_size": 16}}}
    assert problems({**train, "train_decoder": {"num_workers": [1, 8]}}) == []  # 3, 5, 6, 7 run as 2, 4, 4, 4
    [found] = problems({**train, "train_decoder": {"num_workers": [2, 6]}})
    assert found.startswith("train_decoder.num_workers=[2, 6]: decoder.train.batch_size=16") and "into 6 rank" in found
    assert "the sizes of this range that keep the global batch are [2, 4]" in found and "=[2,4]" in found
    for bad in ([2], [3, 1], [0, 2], [1, 2.5], [True, 2]):
        [found] = problems({**train, "train_decoder": {"num_workers": bad}})
        assert found.startswith("train_decoder.num_workers=") and "elastic range [min, max]" in found
    phases = {"joint": {"batch_size": 32, "micro_batch": 1}, "mesh": {"batch_size": 8, "micro_batch": 1}}
    ft = {"enabled": True, "num_workers": 8, "phase_workers": {"joint": [16, 32], "mesh": [4, 16]}, "phases": phases}
    [found] = problems({"finetune": ft})
    assert found.startswith("finetune.phase_workers.mesh=[4, 16]: finetune.phases.mesh.batch_size=8")
    assert "are [4, 8]" in found


def test_the_resource_check_asks_for_the_minimum_and_a_sweep_plans_for_the_maximum():
    from pipeline.resources import train_asks
    from pipeline.sweep.plan import job_resources

    cfg = {"train_decoder": {"num_workers": [2, 8], "cpus_per_worker": 1}, "decoder": {"train": {"batch_size": 16}}}
    [ask] = train_asks(cfg, "train_decoder")
    assert ask.count == 2  # Ray Train starts an elastic phase once its minimum is placed
    assert job_resources(cfg)[0] == 8


def test_restarts_of_an_elastic_phase_name_the_shrink_the_grow_and_the_new_accumulation():
    attempts = [
        {"resumed_from": 0, "world_size": 2, "nodes": ["head", "n2"], "reached": 5, "grad_accum": 1, "micro_batch": 8},
        {"resumed_from": 4, "world_size": 1, "nodes": ["head"], "reached": 9, "grad_accum": 1, "micro_batch": 16},
        {"resumed_from": 8, "world_size": 2, "nodes": ["head", "n3"], "reached": 12, "grad_accum": 1, "micro_batch": 8},
    ]
    shrink, grow = restarts.restarts(attempts)
    assert shrink == {
        "step": 4,
        "steps_redone_at_least": 1,
        "lost_nodes": ["n2"],
        "world_size": 1,
        "world_size_before": 2,
        "change": "shrink",
        "nodes": ["head"],
        "grad_accum": 1,
        "micro_batch": 16,
    }
    assert (grow["change"], grow["lost_nodes"], grow["world_size"], grow["micro_batch"]) == ("grow", [], 2, 8)


def test_finetune_hands_ray_train_its_max_failures_and_its_elastic_range(tmp_path, monkeypatch):
    """The finetune phase through the trained-stage path, to the point where Ray Train would start."""
    import pyarrow as pa

    from cache_schema import latents as lat
    from cache_schema.layout import RunLayout
    from stages.finetune import FinetuneStage

    ctx = RunContext(load_config([f"paths.root={tmp_path}", "finetune.phase_workers.joint=[1,2]"]))
    ctx.cfg["finetune"]["phases"]["joint"]["batch_size"] = 2  # the tiny curriculum's 1 does not split
    assert problems(ctx.cfg) == []
    latents = RunLayout.of(ctx.cfg).latents
    latents.mkdir(parents=True)
    kinds = ["skeleton", "mesh"]
    rows = [dict(segment_id=f"toy/s/{r}", grid="g", row=r, dataset="toy", split="train", kinds=kinds) for r in (0, 1)]
    lat.LatentCache(latents).write_index(pa.Table.from_pylist(rows, schema=lat.INDEX_SCHEMA))  # what the phase checks
    monkeypatch.setattr(restarts, "start_attempt_log", lambda: "attempt log")
    recorded = []
    monkeypatch.setattr(restarts, "record", lambda *args, **kw: recorded.append(kw))
    seen = {}

    class Runtime:  # stands in for pipeline.runtime.Runtime: the fit Ray Train would run
        def start(self):
            pass

        def fit(self, loop_fn, config, num_workers, use_gpu, resources, storage, max_failures, world_sizes):
            seen.update(num_workers=num_workers, max_failures=max_failures, world_sizes=world_sizes, config=config)
            raise RuntimeError("stand-in: no Ray here")

    assert FinetuneStage().run_phase(ctx, "joint", Runtime()) == 1
    assert (seen["num_workers"], seen["max_failures"], seen["world_sizes"]) == ((1, 2), 2, [1, 2])
    assert seen["config"]["attempt_log"] == "attempt log" and recorded == [{"failed": True}]
    assert "plan" not in seen["config"]["loop"]  # each attempt's ranks derive it from their own world size
