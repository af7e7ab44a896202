"""The global batch (issue 15, point 1): `batch_size` is what one optimizer step averages over, spread
over workers x gradient-accumulation micro-batches. 1 worker x accumulation 4, 2 x 2 and 4 x 1
(DDP over gloo, spawned processes) train the same decoder parameters on the same data order."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from test_loader import TAP, make_store

from cache_schema.checkpoints import MODEL_FILE
from pipeline.settings import problems
from vidihand.data.sampler import GridBatchSampler
from vidihand.decoder.config import DecoderConfig
from vidihand.decoder.model import HandDecoder
from vidihand.hands.mano import load_hand_models
from vidihand.hands.synthetic import write_synthetic_mano
from vidihand.training.batching import BatchPlanError, MicroBatchSampler, batch_plan
from vidihand.training.checkpoint import latest_checkpoint

STEPS = 3


def test_batch_plan_derives_accumulation_and_names_the_numbers_that_do_not_divide():
    assert batch_plan(32, 8).grad_accum == 1 and batch_plan(32, 8).micro_batch == 4
    assert batch_plan(32, 8, micro_batch=1).grad_accum == 4
    assert batch_plan(16, 2, grad_accum=4).micro_batch == 2
    with pytest.raises(BatchPlanError, match=r"batch_size=16 \(the global batch\) does not divide into 3 rank"):
        batch_plan(16, 3)
    with pytest.raises(BatchPlanError, match=r"x grad_accum 3 = 6 equal micro-batches; use grad_accum in \[1, 2, 4\]"):
        batch_plan(8, 2, grad_accum=3)
    with pytest.raises(BatchPlanError, match="disagree"):
        batch_plan(8, 2, grad_accum=1, micro_batch=2)
    # Through the CLI's validation layer (exit 2): the key, the global batch and the worker count.
    found = problems({"decoder": {"train": {"batch_size": 16}}, "train_decoder": {"num_workers": 3}})
    assert len(found) == 1 and "decoder.train.batch_size=16" in found[0] and "train_decoder.num_workers=3" in found[0]
    phases = {"joint": {"batch_size": 32, "micro_batch": 1}, "mesh": {"batch_size": 8, "micro_batch": 1}}
    ok = {"finetune": {"enabled": True, "num_workers": 8, "phases": phases}}
    assert problems(ok) == []
    bad = {"finetune": {"enabled": True, "num_workers": 8, "phase_workers": {"mesh": 16}, "phases": phases}}
    assert [p for p in problems(bad) if "finetune.phases.mesh.batch_size=8" in p and "phase_workers.mesh=16" in p]


def test_micro_batches_of_every_rank_are_the_global_batch_whatever_the_resources():
    datasets, grids = ["a"] * 11 + ["b"] * 7, ["g"] * 18
    inner = GridBatchSampler(datasets, grids, 4, seed=3, rank=0, world_size=1, drop_last=False)
    reference = None
    for world, accum in ((1, 4), (2, 2), (4, 1)):
        plan = batch_plan(4, world, accum)
        ranks = [MicroBatchSampler(inner, plan, r).step_batches(2) for r in range(world)]
        steps = [[p for r in range(world) for micro in ranks[r][s] for p in micro] for s in range(len(ranks[0]))]
        assert all(len(m) == 1 for r in ranks for s in r for m in s)
        if reference is None:
            reference = steps
        assert steps == reference
    # The tails (3 of a, 3 of b) do not fill 4 equal parts: cut; every full global batch is kept.
    assert sorted(len(b) for b in inner.epoch_batches(2)) == [3, 3, 4, 4, 4]
    assert len(reference) == 3 and MicroBatchSampler(inner, batch_plan(4, 2, 2), 1).settings() == inner.settings()


def _train_rank(rank: int, world: int, accum: int, root: str, init: str) -> None:
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    from vidihand.decoder.training import TrainSettings, train_decoder

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{init}", rank=rank, world_size=world)
    try:
        settings = TrainSettings.from_dict(
            dict(steps=STEPS, batch_size=4, grad_accum=accum, lr=1e-3, warmup_steps=1, checkpoint_every=STEPS, seed=0)
        )
        store = Path(root)

        def wrap(model):
            return DistributedDataParallel(model, find_unused_parameters=True) if world > 1 else model

        train_decoder(
            store / f"run_{world}x{accum}",
            store / "features",
            store / "segments",
            store / "mano",
            TAP,
            {"preset": "tiny", "in_channels": 8, "max_grid_hw": [4, 4], "max_latent_frames": 4},
            settings,
            "cfg",
            rank=rank,
            world_size=world,
            wrap_model=wrap,
            barrier=dist.barrier,
        )
    finally:
        dist.destroy_process_group()


def test_one_worker_x4_two_x2_four_x1_train_the_same_parameters(tmp_path):
    make_store(tmp_path)
    write_synthetic_mano(tmp_path / "mano", seed=0)
    params = {}
    for world, accum in ((1, 4), (2, 2), (4, 1)):
        init = tmp_path / f"init_{world}"
        torch.multiprocessing.spawn(_train_rank, args=(world, accum, str(tmp_path), str(init)), nprocs=world)
        folder = latest_checkpoint(tmp_path / f"run_{world}x{accum}")
        params[(world, accum)] = load_file(str(folder / MODEL_FILE))
    base = params[(1, 4)]
    largest = 0.0
    for key, runs in params.items():
        assert runs.keys() == base.keys()
        for name in base:
            largest = max(largest, float((runs[name] - base[name]).abs().max()))
    torch.manual_seed(0)  # the loop's initial weights: training moved them far beyond the differences
    fresh = HandDecoder(
        DecoderConfig.from_dict({"preset": "tiny", "in_channels": 8, "max_grid_hw": [4, 4], "max_latent_frames": 4}),
        load_hand_models(tmp_path / "mano"),
    ).state_dict()
    moved = max(float((base[k] - fresh[k]).abs().max()) for k in base)
    print(f"largest parameter difference over 1x4, 2x2, 4x1: {largest:.3e} (largest training update {moved:.3e})")
    # Adam divides by the gradient's own scale, so summation-order noise in a near-zero gradient
    # shows up at ~1e-5 after 3 steps of lr 1e-3; any other data or accumulation is ~1e-3 (the updates).
    assert largest < 5e-5, largest
    assert moved > 20 * largest, (moved, largest)
    # Optimizer steps, not micro-batches: every run stopped at step STEPS with the same LR.
    for world, accum in params:
        state = (latest_checkpoint(tmp_path / f"run_{world}x{accum}") / "state.json").read_text()
        assert f'"step": {STEPS}' in state and f'"steps_done": {STEPS}' in state
