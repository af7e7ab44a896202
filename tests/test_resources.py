"""What a job asks of the Ray cluster is checked against what the cluster has before any stage
runs (pipeline/resources.py): an ask that cannot be placed is exit 2 naming the stage, the ask,
what the cluster has and the largest value that works, keeping the global batch."""

from __future__ import annotations

import pytest
from helpers import run_cli

from pipeline import resources
from pipeline.config import load_config
from pipeline.errors import PipelineError

PAPER = [
    "experiment=vidihand_paper",
    *[f"paths.datasets.{n}=/data/{n}" for n in ("egodex", "arctic", "hot3d", "hoi4d")],
    "hand_model.path=/models/mano",
    "backbone.path=/models/Wan2.1-VACE-1.3B-diffusers",
]
PAPER_STAGES = [
    ("decode", "tasks"),
    ("encode", "actors"),
    ("finetune", "train"),
    ("extract", "actors"),
    ("train_decoder", "train"),
    ("predict", "actors"),
]


@pytest.fixture(scope="module")
def paper() -> dict:
    return load_config(PAPER)


def refusal(asks, live, max_resources=None) -> str:
    try:
        resources.check(asks, live, max_resources)
    except PipelineError as exc:
        return str(exc)
    return ""


def test_stage_1a_s_32_workers_on_24_gpus_are_refused_with_16_and_grad_accum_2(paper):
    asks = resources.stage_asks(paper, PAPER_STAGES)
    joint = next(a for a in asks if a.stage == "finetune phase joint")
    assert (joint.count, joint.per_unit) == (32, {"CPU": 1.0, "GPU": 1.0})
    assert joint.count_key == "finetune.phase_workers.joint"
    found = resources.problems(asks, {"GPU": 24.0, "CPU": 192.0})
    assert len(found) == 1, found  # Stage 1b's 8, the decoder's 8 and the actors' 8 fit on 24 GPUs
    assert found[0] == (
        "finetune phase joint: 32 workers × {GPU: 1, CPU: 1} = 32 GPU, 32 CPU cannot be placed; the cluster "
        "has 24 GPU, 192 CPU. At most 24 workers fit: finetune.phase_workers.joint=24 is refused because the "
        "global batch 32 (finetune.phases.joint.batch_size, micro-batch 1 per worker) is not divisible into 24 "
        "workers — use finetune.phase_workers.joint=16 (grad_accum 2 follows from micro_batch 1; "
        "16 × 2 × 1 = 32, the same global batch)"
    )
    assert "nothing was run" in refusal(asks, {"GPU": 24.0, "CPU": 192.0})
    assert resources.problems(asks, {"GPU": 32.0, "CPU": 64.0}) == []


def test_the_autoscaler_maximum_counts_as_the_cluster(paper):
    asks = resources.stage_asks(paper, PAPER_STAGES)
    assert resources.problems(asks, {"GPU": 8.0, "CPU": 64.0}, {"GPU": 32, "CPU": 512}) == []
    found = resources.problems(asks, {"GPU": 8.0, "CPU": 64.0}, {"GPU": 16})
    assert len(found) == 1 and found[0].startswith("finetune phase joint: 32 workers")
    assert "(live 8 GPU, 64 CPU; ray.max_resources up to 16 GPU, 64 CPU)" in found[0]
    assert "use finetune.phase_workers.joint=16 (grad_accum 2 follows from micro_batch 1" in found[0]
    assert "ray.max_resources: GPU must be a number >= 0" in refusal(asks, {}, {"GPU": "many"})
    assert "give null or a mapping" in refusal(asks, {}, [32])


def test_an_actor_pool_larger_than_the_cluster_is_told_how_many_fit(paper):
    asks = resources.stage_asks(paper, [("extract", "actors")])
    (found,) = resources.problems(asks, {"GPU": 6.0, "CPU": 96.0})
    assert found.startswith("extract: 8 actors × {GPU: 1, CPU: 1} = 8 GPU, 8 CPU cannot be placed")
    assert "6 actors fit: use extract.num_actors=6" in found
    (cpu_bound,) = resources.problems(asks, {"GPU": 8.0, "CPU": 5.0})
    assert "5 actors fit: use extract.num_actors=5" in cpu_bound


def test_a_decoder_with_grad_accum_left_to_the_workers_keeps_its_micro_batch():
    cfg = {
        "train_decoder": {"num_workers": 8, "use_gpu": True, "cpus_per_worker": 2},
        "decoder": {"train": {"batch_size": 16, "grad_accum": None, "micro_batch": None}},
    }
    (ask,) = resources.stage_asks(cfg, [("train_decoder", "train")])
    assert ask.total == {"CPU": 16.0, "GPU": 8.0}
    (found,) = resources.problems([ask], {"GPU": 6.0, "CPU": 64.0})
    # 8 workers x micro-batch 2 = 16; on 6 GPUs: 6 and 5 do not divide 16 by 2, 4 x 2 x 2 does
    assert "train_decoder.num_workers=6 is refused because the global batch 16 (decoder.train.batch_size, " in found
    assert "use train_decoder.num_workers=4 (with decoder.train.grad_accum=2; 4 × 2 × 2 = 16" in found
    (cpus,) = resources.problems([ask], {"GPU": 8.0, "CPU": 8.0})
    assert "At most 4 workers fit: use train_decoder.num_workers=4 (with decoder.train.grad_accum=2" in cpus


def test_what_fits_is_not_refused_and_nothing_fits_says_so():
    cfg = {"decode": {"num_cpus": 4, "num_gpus": 0}, "predict": {"num_actors": 2, "num_cpus": 1, "num_gpus": 1}}
    asks = resources.stage_asks(cfg, [("decode", "tasks"), ("predict", "actors")])
    assert resources.problems(asks, {"CPU": 4.0, "GPU": 2.0}) == []
    decode, predict = resources.problems(asks, {"CPU": 2.0})
    assert decode.startswith("decode: 1 task × {CPU: 4} = 4 CPU cannot be placed; the cluster has 2 CPU")
    assert predict.endswith("Not even one actor fits: lower its GPU, CPU or add nodes (or raise ray.max_resources)")


def test_a_disabled_fine_tune_asks_nothing(paper):
    cfg = {**paper, "finetune": {**paper["finetune"], "enabled": False}}
    assert resources.stage_asks(cfg, [("finetune", "train")]) == []


def test_four_cpu_workers_on_a_real_two_cpu_local_ray_are_refused_before_any_stage_runs(tmp_path):
    root = tmp_path / "run"
    result = run_cli(
        "run",
        f"paths.root={root}",
        "ray.address=null",
        "ray.num_cpus=2",
        "train_decoder.num_workers=4",
        "decoder.train.batch_size=4",
    )
    assert result.returncode == 2, result.stderr
    assert "train_decoder: 4 workers × {CPU: 1} = 4 CPU cannot be placed; the cluster has 2 CPU" in result.stderr
    assert "At most 2 workers fit: use train_decoder.num_workers=2 (with decoder.train.grad_accum=2" in result.stderr
    assert sorted(p.name for p in root.iterdir()) == ["logs"]  # Hydra's log folder only: no stage ran
