"""Hand-overlay fine-tuning of the VACE branch (paper §3.2, Stage 1a / 1b), free of Ray and Hydra:
the `finetune` stage runs `train_vace_phase` on every Ray Train worker. The objective is in
vidihand/finetune/objective.py, the data in vidihand/finetune/data.py.

Only the VACE branch (vace_blocks.*, vace_patch_embedding.*) is trainable; the base DiT is frozen
and gets no optimizer state, so its weights stay bit-identical. The gradient still flows through
the frozen base blocks (hint k enters after block 2k), hence gradient checkpointing on GPU.

Checkpoints (vidihand/training/checkpoint.py) hold `vace.safetensors` (the VACE branch only),
`optimizer.pt` (AdamW + LR schedule) and `state.json` (step, data position in optimizer steps of
the epoch, config hash, last losses, the probe loss before training). Per-sample randomness is a
pure function of (seed, the sample's offset in its global batch, step), so a resumed run continues
exactly as an uninterrupted one, on any resources (`batch_size` is the global batch:
vidihand/training/batching.py).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Mapping
from pathlib import Path

import torch

from cache_schema import latents as lat
from cache_schema.checkpoints import VACE_FILE
from cache_schema.storage import location
from vidihand.backbone import apply_vace_checkpoint, build_backbone, vace_branch_parameter_names
from vidihand.finetune.data import LatentBatches
from vidihand.finetune.distributed import clip_gradients, gather_state, load_optimizer_state
from vidihand.finetune.objective import flow_matching_loss, loss_weights, probe_loss, sample_sigmas, step_generator
from vidihand.finetune.settings import PhaseSettings
from vidihand.training.callbacks import keep_model, no_after_checkpoint, no_barrier, no_log
from vidihand.training.checkpoint import read_optimizer_payload, read_safetensors, resume_point, write_checkpoint
from vidihand.training.schedule import Cadence, lr_scheduler

# --------------------------------------------------------------------------- the trainable set


def trainable_vace_parameters(transformer: torch.nn.Module) -> list[torch.nn.Parameter]:
    """Freeze the whole transformer, then unfreeze exactly the VACE branch; returns its parameters."""
    transformer.requires_grad_(False)
    expected = set(vace_branch_parameter_names(transformer))
    params = []
    for name, param in transformer.named_parameters():
        if name in expected:
            param.requires_grad_(True)
            params.append(param)
    named = {n for n, p in transformer.named_parameters() if p.requires_grad}
    if named != expected:  # a VACE buffer (none in diffusers 0.43) would have no gradient to train
        raise ValueError(f"VACE-branch tensors that are not parameters: {sorted(expected - named)[:5]}")
    return params


def parameter_counts(transformer: torch.nn.Module) -> dict[str, int]:
    """{"trainable": VACE branch, "frozen": everything else} — works on the meta device (no weights)."""
    vace = set(vace_branch_parameter_names(transformer))
    counts = {"trainable": 0, "frozen": 0}
    for name, param in transformer.named_parameters():
        counts["trainable" if name in vace else "frozen"] += param.numel()
    return counts


# --------------------------------------------------------------------------- the loop


def sample_noise(settings: PhaseSettings, step: int, first: int, shape) -> tuple[torch.Tensor, torch.Tensor]:
    """Sigmas [B] and noise `shape` of a micro-batch whose first sample sits at offset `first` of the
    step's global batch: each sample's draws come from its own (seed, offset, step) generator, so a
    global batch gets the same noise on any number of ranks and accumulation steps."""
    sigmas, noise = [], []
    for i in range(shape[0]):
        generator = step_generator(settings.seed, first + i, step)
        sigmas.append(sample_sigmas(1, generator, settings.timestep_scheme, settings.shift))
        noise.append(torch.randn(tuple(shape[1:]), generator=generator))
    return torch.cat(sigmas), torch.stack(noise)


def train_vace_phase(
    out_dir: str | Path,
    backbone: Mapping,
    latents_root: str | Path,
    settings: PhaseSettings,
    config_hash: str,
    init_checkpoint: str | Path | None = None,
    rank: int = 0,
    world_size: int = 1,
    device: torch.device | str = "cpu",
    precision: str = "fp32",
    gradient_checkpointing: bool = False,
    wrap_model: Callable[[torch.nn.Module], torch.nn.Module] = keep_model,
    barrier: Callable[[], None] = no_barrier,
    log: Callable[[int, dict], None] = no_log,
    after_checkpoint: Callable[[int], None] = no_after_checkpoint,
    stop_at: int | None = None,
) -> dict:
    """Train (or resume) one phase; returns {step, losses, probe_start, probe_end, parameters}.

    backbone:        a backbone config (vidihand.backbone.build_backbone); its base weights are loaded
                     in float32 (master weights), precision="bf16" runs the forward under bf16 autocast
    init_checkpoint: VACE-branch safetensors the phase starts from (the previous phase's result)
    stop_at:         end after this step as a kill would (tests); the next call resumes
    The callbacks are described in vidihand/training/callbacks.py.
    """
    out_dir = location(out_dir)  # a folder, or an object-store location (checkpoints go there)
    device = torch.device(device)
    autocast_dtype = {"fp32": None, "bf16": torch.bfloat16}[precision]

    # 1. The transformer in float32, VACE branch from the previous phase, only that branch trainable.
    transformer = build_backbone(
        dict(backbone) | {"precision": "fp32", "vace_checkpoint": None}, device=device
    ).transformer
    if init_checkpoint:
        apply_vace_checkpoint(transformer, init_checkpoint)
    params = trainable_vace_parameters(transformer)
    counts = parameter_counts(transformer)
    if gradient_checkpointing:
        transformer.enable_gradient_checkpointing()
    transformer.train()

    # 2. Resume: weights before wrapping (FSDP shards what it is given), optimizer after.
    step, position, resumed, state = 0, (0, 0), None, {}
    point = resume_point(out_dir, config_hash, "fine-tune", "use another paths.root")
    if point is not None:
        resumed, state = point
        apply_vace_checkpoint(transformer, resumed / VACE_FILE)
        step, position = (
            int(state["step"]),
            (int(state["epoch"]), int(state.get("steps_done", state.get("batches_done", 0)))),
        )
    batches = LatentBatches(latents_root, settings, rank, world_size)
    text_one = read_safetensors(location(latents_root) / lat.PROMPT)["prompt_embeds"].to(device)  # [1, S, text_dim]
    if resumed is None:
        probe_start = probe_loss(transformer, batches, text_one, device, autocast_dtype, settings.seed)
    else:
        probe_start = state.get("probe_start")

    wrapped = wrap_model(transformer)
    if wrapped is not transformer:  # FSDP (use_orig_params) hands back its own views of the parameters
        params = [p for p in wrapped.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=settings.lr, weight_decay=settings.weight_decay)
    scheduler = lr_scheduler(optimizer, settings)
    if resumed is not None:
        extra = read_optimizer_payload(resumed)
        load_optimizer_state(wrapped, optimizer, extra)
        scheduler.load_state_dict(extra["scheduler"])

    # 3. Steps.
    cadence = Cadence.of(settings, log_first=True)
    last: dict = {}
    stream = batches.stream(*position)
    while step < settings.steps:
        epoch, done, micro_batches = next(stream)
        optimizer.zero_grad(set_to_none=True)
        loss_sum, sigma_sum = 0.0, 0.0
        for a, (first, positions) in enumerate(micro_batches):
            x0, context = batches.read(positions)
            sigmas, noise = sample_noise(settings, step, first, x0.shape)
            weights = loss_weights(sigmas, settings.loss_weighting, settings.shift)
            sync = a == len(micro_batches) - 1
            with contextlib.nullcontext() if sync or not hasattr(wrapped, "no_sync") else wrapped.no_sync():
                loss = flow_matching_loss(
                    wrapped,
                    x0.to(device),
                    context.to(device),
                    text_one.expand(len(positions), -1, -1),
                    sigmas.to(device),
                    noise.to(device),
                    weights.to(device),
                    autocast_dtype,
                )
                (loss / len(micro_batches)).backward()  # equal parts: the mean over the global batch
            loss_sum += float(loss.detach())
            sigma_sum += float(sigmas.mean())
        clip_gradients(wrapped, params, settings.grad_clip)
        optimizer.step()
        scheduler.step()  # once per optimizer step: the schedule counts steps, not micro-batches
        step += 1
        parts = len(micro_batches)
        last = {"loss": loss_sum / parts, "sigma": sigma_sum / parts, "lr": scheduler.get_last_lr()[0]}
        if rank == 0 and cadence.log(step):
            log(step, last)
        if cadence.checkpoint(step, stop_at):
            vace_state, optim_payload = gather_state(wrapped, transformer, optimizer, scheduler)
            if rank == 0:
                write_checkpoint(
                    out_dir,
                    step,
                    VACE_FILE,
                    vace_state,
                    optim_payload,
                    {
                        "step": step,
                        "epoch": epoch,
                        "steps_done": done,  # optimizer steps of this epoch: resource-free
                        "config_hash": config_hash,
                        "losses": last,
                        "saved_at": time.time(),
                        "probe_start": probe_start,
                    },
                )
            barrier()
            after_checkpoint(step)
        if step == stop_at:
            return {"step": step, "losses": last, "stopped": True, "parameters": counts}
    probe_end = probe_loss(wrapped, batches, text_one, device, autocast_dtype, settings.seed)  # every rank (FSDP)
    return {
        "step": step,
        "losses": last,
        "probe_start": probe_start,
        "probe_end": probe_end,
        "parameters": counts,
        "drawn": batches.drawn(step),  # {dataset: segments} of the steps trained, every rank's
    }
