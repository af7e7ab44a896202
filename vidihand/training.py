"""Decoder training loop (paper Stage 2), free of Ray: the train_decoder stage runs it on every
Ray Train worker, wrapping the model with DDP from outside (`wrap_model`).

Checkpoints (DESIGN.md §4.6) live in `out_dir/checkpoints/step_NNNNNNN/`:
`model.safetensors` (decoder weights), `state.json` (step, epoch, loader position, config
hash) and `optimizer.pt` (optimizer, LR schedule and RNG states; loaded with
`weights_only=True`). A folder is written under a temporary name and renamed, then
`checkpoints/latest` is updated, so a kill at any moment leaves the previous checkpoint whole.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from .data import build_loader
from .decoder import DecoderConfig, HandDecoder
from .hands.mano import load_hand_models
from .losses import LossConfig, decoder_loss, training_solve_mask

CHECKPOINTS = "checkpoints"
LATEST = "latest"
MODEL_FILE = "model.safetensors"
STATE_FILE = "state.json"
OPTIM_FILE = "optimizer.pt"
CRASH_AT_STEP_ENV = "VIDIHAND_CRASH_AT_STEP"  # tests: die (like kill -9) right after this step's checkpoint


@dataclass
class TrainSettings:
    steps: int = 30000
    batch_size: int = 16
    lr: float = 2e-4
    weight_decay: float = 0.01
    warmup_steps: int = 200
    min_lr_ratio: float = 0.0
    grad_clip: float = 1.0
    checkpoint_every: int = 1000
    log_every: int = 50
    seed: int = 0
    split: str = "train"
    dataset_weights: dict | None = None
    loader_workers: int = 0
    losses: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, values: dict | None) -> TrainSettings:
        values = dict(values or {})
        known = set(cls.__dataclass_fields__)
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown training settings {sorted(unknown)}; known: {sorted(known)}")
        return cls(**values)


def cosine_with_warmup(step: int, warmup: int, total: int, min_ratio: float = 0.0) -> float:
    """LR multiplier: linear warmup over `warmup` steps, then cosine decay to `min_ratio`."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


# --------------------------------------------------------------------------- checkpoints


def latest_checkpoint(out_dir: Path) -> Path | None:
    pointer = Path(out_dir) / CHECKPOINTS / LATEST
    if not pointer.exists():
        return None
    folder = Path(out_dir) / CHECKPOINTS / pointer.read_text().strip()
    return folder if (folder / STATE_FILE).exists() else None


def save_checkpoint(
    out_dir: Path, model: torch.nn.Module, optimizer, scheduler, loader, step: int, epoch: int, config_hash: str
) -> Path:
    root = Path(out_dir) / CHECKPOINTS
    name = f"step_{step:07d}"
    tmp = root / f".{name}.tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}, str(tmp / MODEL_FILE))
    torch.save(
        {"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "torch_rng": torch.get_rng_state()},
        tmp / OPTIM_FILE,
    )
    (tmp / STATE_FILE).write_text(
        json.dumps(
            {
                "step": step,
                "epoch": epoch,
                "loader": loader.state_dict(),
                "config_hash": config_hash,
                "saved_at": time.time(),
            },
            indent=1,
        )
    )
    final = root / name
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    pointer_tmp = root / f".{LATEST}.tmp{os.getpid()}"
    pointer_tmp.write_text(name)
    os.replace(pointer_tmp, root / LATEST)
    return final


def load_decoder_weights(model: torch.nn.Module, folder: Path) -> None:
    model.load_state_dict(load_file(str(Path(folder) / MODEL_FILE)))


# --------------------------------------------------------------------------- the loop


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
    wrap_model: Callable[[torch.nn.Module], torch.nn.Module] = lambda m: m,
    barrier: Callable[[], None] = lambda: None,
    log: Callable[[int, dict], None] = lambda step, scalars: None,
) -> dict:
    """Train (or resume training) one decoder on one tap; returns the final step and losses."""
    out_dir = Path(out_dir)
    device = torch.device(device)
    torch.manual_seed(settings.seed)  # identical initial weights on every rank

    # 1. Model, optimizer, schedule.
    model = HandDecoder(DecoderConfig.from_dict(decoder_config), load_hand_models(hand_model_path)).to(device)
    optimizer = torch.optim.AdamW(model.parameters(), lr=settings.lr, weight_decay=settings.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: cosine_with_warmup(s, settings.warmup_steps, settings.steps, settings.min_lr_ratio)
    )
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
    resumed = latest_checkpoint(out_dir)
    if resumed is not None:
        state = json.loads((resumed / STATE_FILE).read_text())
        if state["config_hash"] != config_hash:
            raise ValueError(
                f"{resumed}: checkpoint of another training config ({state['config_hash'][:12]} vs "
                f"{config_hash[:12]}); use another output folder or force=true"
            )
        load_decoder_weights(model, resumed)
        extra = torch.load(resumed / OPTIM_FILE, weights_only=True)
        optimizer.load_state_dict(extra["optimizer"])
        scheduler.load_state_dict(extra["scheduler"])
        torch.set_rng_state(extra["torch_rng"])
        loader.load_state_dict(state["loader"])  # the loader keeps its own epoch and position
        step = int(state["step"])
    trained = wrap_model(model)

    # 3. Steps.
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
            if rank == 0 and (step % settings.log_every == 0 or step == settings.steps):
                log(step, last_terms)
            if step % settings.checkpoint_every == 0 or step == settings.steps:
                if rank == 0:
                    save_checkpoint(out_dir, model, optimizer, scheduler, loader, step, loader.epoch, config_hash)
                barrier()
                if os.environ.get(CRASH_AT_STEP_ENV) == str(step):
                    os._exit(137)
            if step >= settings.steps:
                break
    return {"step": step, "losses": last_terms, "parameters": model.num_parameters()}
