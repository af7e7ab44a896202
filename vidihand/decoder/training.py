"""Decoder training loop (paper Stage 2), free of Ray: the train_decoder stage runs it on every
Ray Train worker, wrapping the model with DDP from outside (`wrap_model`).

Checkpoints (vidihand/training/checkpoint.py) hold `model.safetensors` (the decoder's weights),
`optimizer.pt` (optimizer, LR schedule and torch RNG states) and `state.json` (step, epoch, loader
position, config hash). A resumed run continues with the same step count and data position.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors.torch import load_file

from cache_schema.checkpoints import MODEL_FILE
from vidihand.data import build_loader
from vidihand.decoder.config import DecoderConfig
from vidihand.decoder.losses import LossConfig, decoder_loss, training_solve_mask
from vidihand.decoder.model import HandDecoder
from vidihand.hands.mano import load_hand_models
from vidihand.training.callbacks import keep_model, no_after_checkpoint, no_barrier, no_log
from vidihand.training.checkpoint import read_optimizer_payload, resume_point, write_checkpoint
from vidihand.training.schedule import Cadence, lr_scheduler
from vidihand.training.settings import LoopSettings


@dataclass(kw_only=True)
class TrainSettings(LoopSettings):
    steps: int = 30000
    batch_size: int = 16
    lr: float = 2e-4
    warmup_steps: int = 200
    checkpoint_every: int = 1000
    log_every: int = 50
    loader_workers: int = 0
    losses: dict = field(default_factory=dict)  # LossConfig.from_dict overrides


def load_decoder_weights(model: torch.nn.Module, folder: Path) -> None:
    """Load a checkpoint folder's `model.safetensors` into `model`."""
    model.load_state_dict(load_file(str(Path(folder) / MODEL_FILE)))


def save_decoder_checkpoint(
    out_dir: Path, model: torch.nn.Module, optimizer, scheduler, loader, step: int, config_hash: str
) -> Path:
    """Rank 0: the decoder's weights, optimizer/schedule/RNG states and loader position."""
    return write_checkpoint(
        out_dir,
        step,
        MODEL_FILE,
        model.state_dict(),
        {"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "torch_rng": torch.get_rng_state()},
        {
            "step": step,
            "epoch": loader.epoch,
            "loader": loader.state_dict(),
            "config_hash": config_hash,
            "saved_at": time.time(),
        },
    )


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
) -> dict:
    """Train (or resume training) one decoder on one tap; returns the final step and losses.

    The callbacks are described in vidihand/training/callbacks.py.
    """
    out_dir = Path(out_dir)
    device = torch.device(device)
    torch.manual_seed(settings.seed)  # identical initial weights on every rank

    # 1. Model, optimizer, schedule.
    model = HandDecoder(DecoderConfig.from_dict(decoder_config), load_hand_models(hand_model_path)).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    scheduler = lr_scheduler(optimizer, settings)
    loader = build_loader(
        features_root,
        segments_root,
        tap,
        split=settings.split,
        batch_size=settings.batch_size,
        seed=settings.seed,
        rank=rank,
        world_size=world_size,
        num_workers=settings.loader_workers,
        dataset_weights=settings.dataset_weights,
        drop_last=False,
    )
    if len(loader) == 0:
        raise ValueError(f"no training batches: split {settings.split!r} of {features_root} is empty for tap {tap}")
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
        loader.load_state_dict(state["loader"])  # the loader keeps its own epoch and position
        step = int(state["step"])
    trained = wrap_model(model)

    # 3. Steps.
    cadence = Cadence.of(settings)
    last_terms: dict = {}
    while step < settings.steps:
        for batch in loader:  # one epoch (or its remainder after a resume)
            batch = batch.to(device)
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
            optimizer.zero_grad(set_to_none=True)
            result.total.backward()
            if settings.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), settings.grad_clip)
            optimizer.step()
            scheduler.step()
            step += 1
            last_terms = {"loss/total": float(result.total.detach())}
            last_terms.update({f"loss/{k}": float(v.detach()) for k, v in result.terms.items()})
            last_terms["lr"] = scheduler.get_last_lr()[0]
            if rank == 0 and cadence.log(step):
                log(step, last_terms)
            if cadence.checkpoint(step):
                if rank == 0:
                    save_decoder_checkpoint(out_dir, model, optimizer, scheduler, loader, step, config_hash)
                barrier()
                after_checkpoint(step)
            if step >= settings.steps:
                break
    return {"step": step, "losses": last_terms, "parameters": model.num_parameters()}
