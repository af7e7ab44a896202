"""Decoder training loop (paper Stage 2), free of Ray: the train_decoder stage runs it on every
Ray Train worker, wrapping the model with DDP from outside (`wrap_model`).

Checkpoints (vidihand/training/checkpoint.py) hold `model.safetensors` (the decoder's weights),
`optimizer.pt` (optimizer, LR schedule and torch RNG states) and `state.json` (step, epoch, loader
position, config hash). A resumed run continues with the same step count and data position.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from cache_schema.checkpoints import MODEL_FILE
from cache_schema.storage import location
from vidihand.data import build_loader
from vidihand.data.loader import FeatureLoader
from vidihand.decoder.config import DecoderConfig
from vidihand.decoder.losses import LossConfig, decoder_loss, training_solve_mask
from vidihand.decoder.model import HandDecoder
from vidihand.hands.mano import load_hand_models
from vidihand.training.batching import BatchPlan, MicroBatchSampler, datasets_drawn
from vidihand.training.callbacks import keep_model, no_after_checkpoint, no_barrier, no_log
from vidihand.training.checkpoint import read_optimizer_payload, read_safetensors, resume_point, write_checkpoint
from vidihand.training.schedule import Cadence, lr_scheduler
from vidihand.training.settings import LoopSettings


@dataclass(kw_only=True)
class TrainSettings(LoopSettings):
    steps: int = 30000
    batch_size: int = 16  # global (paper tex:1102): per rank batch_size / (workers x grad_accum)
    lr: float = 2e-4
    warmup_steps: int = 200
    checkpoint_every: int = 1000
    log_every: int = 50
    loader_workers: int = 0
    losses: dict = field(default_factory=dict)  # LossConfig.from_dict overrides


def load_decoder_weights(model: torch.nn.Module, folder: Path) -> None:
    """Load a checkpoint folder's `model.safetensors` into `model`."""
    model.load_state_dict(read_safetensors(location(folder) / MODEL_FILE))


def save_decoder_checkpoint(
    out_dir: Path,
    model: torch.nn.Module,
    optimizer,
    scheduler,
    loader,
    step: int,
    config_hash: str,
    plan: BatchPlan | None = None,
) -> Path:
    """Rank 0: the decoder's weights, optimizer/schedule/RNG states and loader position (in steps)."""
    position = loader.state_dict()
    if plan is not None:  # micro-batches of this rank -> optimizer steps of the epoch (resource-free)
        position["steps_done"] = position.pop("batches_done") // plan.grad_accum
    return write_checkpoint(
        out_dir,
        step,
        MODEL_FILE,
        model.state_dict(),
        {"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "torch_rng": torch.get_rng_state()},
        {
            "step": step,
            "epoch": loader.epoch,
            "loader": position,
            "config_hash": config_hash,
            "saved_at": time.time(),
        },
    )


def _micro_step(trained: torch.nn.Module, batch, loss_cfg: LossConfig, grad_accum: int) -> dict:
    """Forward and backward of one micro-batch; its loss scaled by 1 / grad_accum (equal parts)."""
    targets = batch.targets
    grid_hw = tuple(batch.features.shape[-2:])
    out = trained(
        batch.features.float(),
        batch.intrinsics,
        batch.num_frames,
        solve_mask=training_solve_mask(targets, grid_hw),
        image_size=batch.image_size,
    )
    result = decoder_loss(out, targets, batch.intrinsics, loss_cfg)
    (result.total / grad_accum).backward()
    terms = {"total": float(result.total.detach())}
    terms.update({k: float(v.detach()) for k, v in result.terms.items()})
    return terms


def global_batch_loader(
    features_root,
    segments_root,
    tap: str,
    plan: BatchPlan,
    rank: int,
    *,
    split,
    seed,
    num_workers,
    dataset_weights,
    node_cache: dict | None = None,
) -> FeatureLoader:
    """The loader of this rank's micro-batches (vidihand/training/batching.py): the epoch is cut into
    global batches as one process would cut it, then each is split into world x accum parts."""
    base = build_loader(
        features_root,
        segments_root,
        tap,
        split=split,
        batch_size=plan.global_batch,
        seed=seed,
        rank=0,
        world_size=1,
        num_workers=0,
        dataset_weights=dataset_weights,
        drop_last=False,
        node_cache=node_cache,
    )
    sampler = MicroBatchSampler(base.sampler, plan, rank)
    return FeatureLoader(base.reader, sampler, num_workers=num_workers)


def load_loader_position(loader: FeatureLoader, saved: dict, plan: BatchPlan) -> None:
    """A saved position counts optimizer steps of the epoch; this rank's loader counts micro-batches."""
    saved = dict(saved)
    steps = saved.pop("steps_done") if "steps_done" in saved else saved["batches_done"]  # older: per-rank batches
    saved["batches_done"] = int(steps) * plan.grad_accum
    loader.load_state_dict(saved)


def train_decoder(
    out_dir: str | Path,
    features_root: str | Path,
    segments_root: str | Path,
    hand_model_path: str | Path,
    tap: str,
    decoder_config: dict,
    settings: TrainSettings,
    config_hash: str,
    rank: int = 0,
    world_size: int = 1,
    device: torch.device | str = "cpu",
    wrap_model: Callable[[torch.nn.Module], torch.nn.Module] = keep_model,
    barrier: Callable[[], None] = no_barrier,
    log: Callable[[int, dict], None] = no_log,
    after_checkpoint: Callable[[int], None] = no_after_checkpoint,
    node_cache: dict | None = None,
    elastic_sizes: list[int] | None = None,
) -> dict:
    """Train (or resume training) one decoder on one tap; returns the final step and losses.

    The callbacks are described in vidihand/training/callbacks.py. `node_cache`: read the feature
    shards through a node-local cache (vidihand.data.loader.build_loader); the batches are the same.
    `elastic_sizes`: every world size this training may resume on (an elastic range): the epoch's
    short batches are cut alike on each (vidihand/training/batching.py).
    """
    out_dir = location(out_dir)  # a folder, or an object-store location (checkpoints go there)
    device = torch.device(device)
    torch.manual_seed(settings.seed)  # identical initial weights on every rank

    # 1. Model, optimizer, schedule.
    model = HandDecoder(DecoderConfig.from_dict(decoder_config), load_hand_models(hand_model_path)).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    scheduler = lr_scheduler(optimizer, settings)
    plan = settings.plan(world_size, key="decoder.train.batch_size", elastic_sizes=elastic_sizes)
    loader = global_batch_loader(
        features_root,
        segments_root,
        tap,
        plan,
        rank,
        split=settings.split,
        seed=settings.seed,
        num_workers=settings.loader_workers,
        dataset_weights=settings.dataset_weights,
        node_cache=node_cache,
    )
    if len(loader) == 0:
        raise ValueError(
            f"no training batches: split {settings.split!r} of {features_root} has no global batch of "
            f"{plan.global_batch} (in {plan.parts} equal parts) for tap {tap}"
        )
    loss_cfg = LossConfig.from_dict(settings.losses)

    # 2. Resume from the last checkpoint, if any (same step count, same data position).
    step = 0
    resumed = resume_point(out_dir, config_hash, "training", "use another output folder")
    if resumed is not None:
        folder, state = resumed
        load_decoder_weights(model, folder)
        extra = read_optimizer_payload(folder)
        optimizer.load_state_dict(extra["optimizer"])
        scheduler.load_state_dict(extra["scheduler"])
        torch.set_rng_state(extra["torch_rng"])
        load_loader_position(loader, state["loader"], plan)  # the loader keeps its own epoch and position
        step = int(state["step"])
    trained = wrap_model(model)

    # 3. Steps.
    cadence = Cadence.of(settings)
    last_terms: dict = {}
    micro = iter(())
    while step < settings.steps:
        # One optimizer step: grad_accum micro-batches on this rank, gradients synchronised once.
        optimizer.zero_grad(set_to_none=True)
        totals: dict = {}
        for a in range(plan.grad_accum):
            batch = next(micro, None)
            if batch is None:  # the epoch ended (or a resume left none of it): the next one
                micro = iter(loader)
                batch = next(micro)
            sync = a == plan.grad_accum - 1
            with contextlib.nullcontext() if sync or not hasattr(trained, "no_sync") else trained.no_sync():
                result = _micro_step(trained, batch.to(device), loss_cfg, plan.grad_accum)
            for key, value in result.items():
                totals[key] = totals.get(key, 0.0) + value / plan.grad_accum
        if settings.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(model.parameters(), settings.grad_clip)
        optimizer.step()
        scheduler.step()  # once per optimizer step: the schedule counts steps, not micro-batches
        step += 1
        last_terms = {"loss/total": totals.pop("total")}
        last_terms.update({f"loss/{k}": v for k, v in totals.items()})
        last_terms["lr"] = scheduler.get_last_lr()[0]
        if rank == 0 and cadence.log(step):
            log(step, last_terms)
        if cadence.checkpoint(step):
            if rank == 0:
                save_decoder_checkpoint(out_dir, model, optimizer, scheduler, loader, step, config_hash, plan)
            barrier()
            after_checkpoint(step)
    drawn = datasets_drawn(loader.sampler, loader.reader.catalog.datasets, step)  # {dataset: segments} trained on
    return {"step": step, "losses": last_terms, "parameters": model.num_parameters(), "drawn": drawn}
