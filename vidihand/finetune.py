"""Hand-overlay fine-tuning of the VACE branch (paper §3.2, Stage 1a / 1b), free of Ray and Hydra.

The objective is rectified-flow matching as Wan/VACE are trained (wan_vace.md §5.1), on latents
the `encode` stage cached (so the VAE encoder never runs here):

    x0  = norm(E(overlay target))                           [B, 16, F, H, W]
    c   = VACE context of the input clip                     [B, 96, F, H, W]
    eps ~ N(0, I),  sigma ~ the Wan training grid (below),  t = 1000 * sigma
    x_t = (1 - sigma) * x0 + sigma * eps
    L   = mean_b  w(t_b) * mean((v(x_t, t, text, c) - (eps - x0))^2)

Timesteps (choice, written down because the paper does not say): DiffSynth-Studio's Wan trainer,
the public trainer that handles VACE — sigma is drawn uniformly from the 1000-entry training
grid sigma_i = shift*s_i / (1 + (shift-1)*s_i), s = linspace(1, 0, 1001)[:-1], shift 5 (the same
shift the sampler uses), with the loss weight w(t) = exp(-2((t-500)/1000)^2) - min, normalised to
mean 1 over the grid. `timestep_scheme` / `loss_weighting` switch to logit-normal or uniform
sigmas and to unit weights.

Only the VACE branch (vace_blocks.*, vace_patch_embedding.*) is trainable; the base DiT is frozen
and gets no optimizer state, so its weights stay bit-identical. The gradient still flows through
the frozen base blocks (hint k enters after block 2k), hence gradient checkpointing on GPU.

Checkpoints (DESIGN.md §4.6) live in `out_dir/checkpoints/step_NNNNNNN/`: `vace.safetensors`
(the VACE branch only), `state.json` (step, data position, config hash, last losses) and
`optimizer.pt` (AdamW + LR schedule, loaded with `weights_only=True`); written under a temporary
name, renamed, then `checkpoints/latest` is pointed at it. Per-step randomness is a pure function
of (seed, rank, step), so a resumed run continues exactly as an uninterrupted one.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from cache_schema import latents as lat
from vidihand.backbone import (
    TINY_TRANSFORMER,
    TINY_VAE,
    apply_vace_checkpoint,
    build_backbone,
    frames_to_video,
    save_vace_checkpoint,
    vace_branch_parameter_names,
)
from vidihand.backbone.conditioning import check_clip_size, normalized_latents
from vidihand.data.sampler import GridBatchSampler
from vidihand.training import CHECKPOINTS, CRASH_AT_STEP_ENV, LATEST, STATE_FILE, cosine_with_warmup, latest_checkpoint

VACE_FILE = "vace.safetensors"
OPTIM_FILE = "optimizer.pt"
TIMESTEP_SCHEMES = ("shifted_grid", "logit_normal", "uniform")
LOSS_WEIGHTINGS = ("wan", "none")
PROBE_SIGMAS = (0.25, 0.5, 0.75)  # fixed noise levels of the before/after "probe" loss


# --------------------------------------------------------------------------- encoding (the encode stage)


def load_vae(backbone: Mapping, device: str | torch.device = "cpu"):
    """Only the Wan VAE of a backbone config (float32, eval): the encode stage needs no transformer."""
    if backbone.get("source") == "tiny":
        from vidihand.backbone.models import build_tiny_models

        # The same seeded construction as Backbone.tiny, so the VAE weights are identical.
        _, vae = build_tiny_models(
            backbone.get("transformer") or TINY_TRANSFORMER,
            backbone.get("vae") or TINY_VAE,
            seed=int(backbone.get("seed", 0)),
        )
    else:
        from diffusers import AutoencoderKLWan

        from vidihand.backbone import check_local_folder

        folder = check_local_folder(backbone["path"], components=("vae",))
        vae = AutoencoderKLWan.from_pretrained(
            str(folder), subfolder="vae", local_files_only=True, use_safetensors=True
        )
    return vae.float().eval().requires_grad_(False).to(device)


class LatentEncoder:
    """Normalised VAE latents of clips, exactly as the VACE context's halves are computed
    (posterior mode, float32 VAE; vidihand.backbone.conditioning)."""

    def __init__(self, vae, patch_size=(1, 2, 2)):
        self.vae = vae
        self.patch_size = tuple(patch_size)
        self.device = next(vae.parameters()).device

    @torch.no_grad()
    def latents(self, frames: np.ndarray) -> np.ndarray:
        """uint8 frames [T, H, W, 3] -> norm(E(clip)) [16, F_lat, H/8, W/8] float32."""
        check_clip_size(self.vae, self.patch_size, *frames.shape[:3])
        video = frames_to_video(frames).to(self.device)
        with torch.autocast(device_type=self.device.type, enabled=False):
            return normalized_latents(self.vae, video)[0].float().cpu().numpy()

    def inactive(self, num_frames: int, height: int, width: int) -> np.ndarray:
        """norm(E(all-zero clip)) [16, F_lat, H/8, W/8]: the context's clip-independent half
        (frames of value 127.5 are the zero video; built directly in [-1, 1])."""
        check_clip_size(self.vae, self.patch_size, num_frames, height, width)
        zeros = torch.zeros(1, 3, num_frames, height, width, device=self.device)
        with torch.no_grad(), torch.autocast(device_type=self.device.type, enabled=False):
            return normalized_latents(self.vae, zeros)[0].float().cpu().numpy()


# --------------------------------------------------------------------------- settings


@dataclass
class PhaseSettings:
    """One curriculum phase (the paper's Stage 1a or 1b)."""

    kind: str = "skeleton"  # overlay target: skeleton | mesh
    steps: int = 25000
    batch_size: int = 1  # per rank
    lr: float = 1e-4
    weight_decay: float = 0.01
    warmup_steps: int = 500
    min_lr_ratio: float = 0.0
    grad_clip: float = 1.0
    checkpoint_every: int = 500
    log_every: int = 10
    seed: int = 0
    split: str = "train"
    datasets: list | None = None  # None: every dataset in the latent cache
    dataset_weights: dict | None = None  # e.g. {arctic: 0.283, hot3d: 0.717}; None: segment-proportional
    timestep_scheme: str = "shifted_grid"
    shift: float = 5.0
    loss_weighting: str = "wan"
    init_from: str | None = None  # the phase whose final VACE branch this one starts from

    @classmethod
    def from_dict(cls, values: Mapping | None) -> PhaseSettings:
        values = dict(values or {})
        unknown = set(values) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(
                f"unknown fine-tune phase settings {sorted(unknown)}; known: {sorted(cls.__dataclass_fields__)}"
            )
        settings = cls(**values)
        if settings.kind not in lat.KINDS:
            raise ValueError(f"phase kind must be one of {lat.KINDS}, got {settings.kind!r}")
        if settings.timestep_scheme not in TIMESTEP_SCHEMES:
            raise ValueError(f"timestep_scheme must be one of {TIMESTEP_SCHEMES}, got {settings.timestep_scheme!r}")
        if settings.loss_weighting not in LOSS_WEIGHTINGS:
            raise ValueError(f"loss_weighting must be one of {LOSS_WEIGHTINGS}, got {settings.loss_weighting!r}")
        return settings

    def to_dict(self) -> dict:
        return asdict(self)


# --------------------------------------------------------------------------- timesteps and loss


def training_sigmas(shift: float = 5.0, num_train_timesteps: int = 1000) -> torch.Tensor:
    """The Wan training grid [1000]: shifted linspace(1, 0, 1001)[:-1], from 1 down to ~0.005 (shift 5)."""
    s = torch.linspace(1.0, 0.0, num_train_timesteps + 1, dtype=torch.float64)[:-1]
    return (shift * s / (1 + (shift - 1) * s)).float()


def sample_sigmas(
    batch: int, generator: torch.Generator, scheme: str = "shifted_grid", shift: float = 5.0
) -> torch.Tensor:
    """[batch] noise levels sigma in (0, 1] for one training step."""
    if scheme == "shifted_grid":
        grid = training_sigmas(shift)
        return grid[torch.randint(0, len(grid), (batch,), generator=generator)]
    if scheme == "logit_normal":  # finetrainers' logit_normal (mean 0, std 1), no shift
        return torch.sigmoid(torch.randn(batch, generator=generator))
    if scheme == "uniform":
        return torch.rand(batch, generator=generator)
    raise ValueError(f"unknown timestep scheme {scheme!r}; known: {TIMESTEP_SCHEMES}")


def loss_weights(sigmas: torch.Tensor, weighting: str = "wan", shift: float = 5.0) -> torch.Tensor:
    """[B] per-sample loss weight. "wan": the bell exp(-2((t-500)/1000)^2) over t = 1000 sigma, minus its
    minimum on the training grid, scaled so its mean over the grid is 1 (≈2.08 at t=500, 0 at t=1000)."""
    if weighting == "none":
        return torch.ones_like(sigmas)
    if weighting != "wan":
        raise ValueError(f"unknown loss weighting {weighting!r}; known: {LOSS_WEIGHTINGS}")

    def bell(t: torch.Tensor) -> torch.Tensor:
        return torch.exp(-2 * ((t - 500.0) / 1000.0) ** 2)

    grid = bell(training_sigmas(shift).double() * 1000)
    floor, scale = grid.min(), len(grid) / (grid - grid.min()).sum()
    return ((bell(sigmas.double() * 1000) - floor) * scale).clamp_min(0).to(sigmas.dtype)


def flow_matching_loss(
    model,
    x0: torch.Tensor,
    context: torch.Tensor,
    text: torch.Tensor,
    sigmas: torch.Tensor,
    noise: torch.Tensor,
    weights: torch.Tensor | None = None,
    autocast_dtype: torch.dtype | None = None,
) -> torch.Tensor:
    """Weighted flow-matching loss of one batch (scalar float32).

    model:   WanVACETransformer3DModel (or its DDP/FSDP wrapper); called through its own forward, so
             diffusers' gradient checkpointing applies
    x0:      [B, 16, F, H, W] target latents      context: [B, 96, F, H, W]
    text:    [B, S, text_dim]                      sigmas, weights: [B]      noise: like x0
    """
    if x0.shape[2:] != context.shape[2:]:
        raise ValueError(f"context grid {tuple(context.shape[2:])} differs from the latent grid {tuple(x0.shape[2:])}")
    s = sigmas.view(-1, 1, 1, 1, 1).to(x0.dtype)
    x_t = (1 - s) * x0 + s * noise
    target = noise - x0  # the velocity dx_t / dsigma
    timestep = sigmas * 1000.0  # float t on the training grid (not rounded: x_t uses the same sigma)
    amp = (
        torch.autocast(device_type=x0.device.type, dtype=autocast_dtype)
        if autocast_dtype is not None
        else contextlib.nullcontext()
    )
    with amp:
        velocity = model(
            hidden_states=x_t,
            timestep=timestep,
            encoder_hidden_states=text,
            control_hidden_states=context,
            return_dict=False,
        )[0]
    per_sample = (velocity.float() - target.float()).pow(2).mean(dim=(1, 2, 3, 4))
    if weights is not None:
        per_sample = per_sample * weights.to(per_sample)
    return per_sample.mean()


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


def step_generator(seed: int, rank: int, step: int) -> torch.Generator:
    """The CPU generator of one (rank, step): sigmas and noise never depend on what ran before."""
    digest = hashlib.sha256(f"vidihand-finetune:{seed}:{rank}:{step}".encode()).digest()
    return torch.Generator(device="cpu").manual_seed(int.from_bytes(digest[:8], "big") & ((1 << 63) - 1))


# --------------------------------------------------------------------------- data


class LatentBatches:
    """Batches of (x0, context) from the latent cache for one phase: one grid and one dataset per
    batch, dataset weights, rank sharding and exact resume (vidihand.data.sampler)."""

    def __init__(self, root: str | Path, settings: PhaseSettings, rank: int = 0, world_size: int = 1):
        self.cache = lat.LatentCache(root)
        self.kind = settings.kind
        rows = [
            r
            for r in self.cache.index().to_pylist()
            if r["split"] == settings.split
            and settings.kind in r["kinds"]
            and (not settings.datasets or r["dataset"] in settings.datasets)
        ]
        if not rows:
            raise ValueError(
                f"{root}: no {settings.kind} latents for split {settings.split!r}"
                + (f" in datasets {settings.datasets}" if settings.datasets else "")
                + "; run stage=encode, or check the phase's split/datasets/kind"
            )
        self.rows = rows
        self.sampler = GridBatchSampler(
            [r["dataset"] for r in rows],
            [r["grid"] for r in rows],
            settings.batch_size,
            seed=settings.seed,
            rank=rank,
            world_size=world_size,
            dataset_weights=settings.dataset_weights,
            drop_last=True,
        )
        self._inactive: dict[str, np.ndarray] = {}

    def read(self, positions: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """x0 [B, 16, F, H, W] and context [B, 96, F, H, W], float32 on the CPU."""
        x0, context = [], []
        for i in positions:
            row = self.rows[i]
            grid = row["grid"]
            if grid not in self._inactive:
                self._inactive[grid] = self.cache.read(grid, lat.INACTIVE, 0)
            x0.append(self.cache.read(grid, self.kind, row["row"]).astype(np.float32))
            context.append(lat.vace_context(self._inactive[grid], self.cache.read(grid, lat.CONTROL, row["row"])))
        return torch.from_numpy(np.stack(x0)), torch.from_numpy(np.stack(context))

    def stream(self, epoch: int, done: int):
        """(epoch, batches_done_after, positions) from a saved position on, forever."""
        while True:
            batches = self.sampler.rank_batches(epoch)
            for index in range(done, len(batches)):
                yield epoch, index + 1, batches[index]
            epoch, done = epoch + 1, 0


# --------------------------------------------------------------------------- checkpoints


def save_checkpoint(
    out_dir: Path,
    transformer,
    vace_state: dict | None,
    optim_state: dict,
    step: int,
    position: tuple[int, int],
    config_hash: str,
    losses: dict,
    extra: dict | None = None,
) -> Path:
    """Rank 0: the VACE branch + training state, atomically; returns the folder."""
    from safetensors.torch import save_file

    root = Path(out_dir) / CHECKPOINTS
    name = f"step_{step:07d}"
    tmp = root / f".{name}.tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    if vace_state is None:
        save_vace_checkpoint(transformer, tmp / VACE_FILE)
    else:  # gathered from FSDP shards
        save_file({k: v.detach().cpu().contiguous() for k, v in vace_state.items()}, str(tmp / VACE_FILE))
    torch.save(optim_state, tmp / OPTIM_FILE)
    (tmp / STATE_FILE).write_text(
        json.dumps(
            {
                "step": step,
                "epoch": position[0],
                "batches_done": position[1],
                "config_hash": config_hash,
                "losses": losses,
                "saved_at": time.time(),
                **(extra or {}),
            },
            indent=1,
        )
    )
    final = root / name
    shutil.rmtree(final, ignore_errors=True)
    os.replace(tmp, final)
    pointer = root / f".{LATEST}.tmp{os.getpid()}"
    pointer.write_text(name)
    os.replace(pointer, root / LATEST)
    return final


def _is_fsdp(model) -> bool:
    try:
        from torch.distributed.fsdp import FullyShardedDataParallel
    except ImportError:
        return False
    return isinstance(model, FullyShardedDataParallel)


def _gather_state(wrapped, optimizer, scheduler) -> tuple[dict | None, dict]:
    """(VACE tensors or None for "read them off the module", optimizer state). Under FSDP every
    rank must call this: the full state is gathered onto rank 0."""
    if not _is_fsdp(wrapped):
        return None, {"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict()}
    from torch.distributed.fsdp import FullOptimStateDictConfig, FullStateDictConfig, StateDictType
    from torch.distributed.fsdp import FullyShardedDataParallel as FSDP

    with FSDP.state_dict_type(
        wrapped,
        StateDictType.FULL_STATE_DICT,
        FullStateDictConfig(offload_to_cpu=True, rank0_only=True),
        FullOptimStateDictConfig(offload_to_cpu=True, rank0_only=True),
    ):
        full = wrapped.state_dict()
        optim = FSDP.optim_state_dict(wrapped, optimizer)
    vace = {k: v for k, v in full.items() if k.startswith(("vace_blocks.", "vace_patch_embedding."))}
    return vace, {"optimizer": optim, "scheduler": scheduler.state_dict()}


def _load_optimizer(wrapped, optimizer, state: dict) -> None:
    if _is_fsdp(wrapped):
        from torch.distributed.fsdp import FullyShardedDataParallel as FSDP

        optimizer.load_state_dict(FSDP.optim_state_dict_to_load(wrapped, optimizer, state["optimizer"]))
    else:
        optimizer.load_state_dict(state["optimizer"])


# --------------------------------------------------------------------------- the loop


@torch.no_grad()
def probe_loss(model, batches: LatentBatches, text: torch.Tensor, device, autocast_dtype=None, seed: int = 0) -> float:
    """Unweighted loss on the first segment at fixed sigmas and fixed noise: a deterministic
    "did it learn" number (the training loss itself jumps with the random sigma of each step)."""
    x0, context = batches.read([0])
    generator = step_generator(seed, -1, -1)
    noise = torch.randn(x0.shape, generator=generator)
    losses = [
        flow_matching_loss(
            model,
            x0.to(device),
            context.to(device),
            text[:1],
            torch.tensor([s], device=device),
            noise.to(device),
            autocast_dtype=autocast_dtype,
        )
        for s in PROBE_SIGMAS
    ]
    return float(torch.stack(losses).mean())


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
    wrap_model: Callable[[torch.nn.Module], torch.nn.Module] = lambda m: m,
    barrier: Callable[[], None] = lambda: None,
    log: Callable[[int, dict], None] = lambda step, scalars: None,
    stop_at: int | None = None,
) -> dict:
    """Train (or resume) one phase; returns {step, losses, probe_start, probe_end, parameters}.

    backbone:        a backbone config (vidihand.backbone.build_backbone); its base weights are loaded
                     in float32 (master weights), precision="bf16" runs the forward under bf16 autocast
    init_checkpoint: VACE-branch safetensors the phase starts from (the previous phase's result)
    stop_at:         end after this step as a kill would (tests); the next call resumes
    """
    out_dir = Path(out_dir)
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
    step, position, resumed = 0, (0, 0), latest_checkpoint(out_dir)
    if resumed is not None:
        state = json.loads((resumed / STATE_FILE).read_text())
        if state["config_hash"] != config_hash:
            raise ValueError(
                f"{resumed}: checkpoint of another fine-tune config ({state['config_hash'][:12]} vs "
                f"{config_hash[:12]}); use another paths.root or force=true"
            )
        apply_vace_checkpoint(transformer, resumed / VACE_FILE)
        step, position = int(state["step"]), (int(state["epoch"]), int(state["batches_done"]))
    batches = LatentBatches(latents_root, settings, rank, world_size)
    text_one = load_file(str(Path(latents_root) / lat.PROMPT))["prompt_embeds"].to(device)  # [1, S, text_dim]
    if resumed is None:
        probe_start = probe_loss(transformer, batches, text_one, device, autocast_dtype, settings.seed)
    else:
        probe_start = state.get("probe_start")

    wrapped = wrap_model(transformer)
    if wrapped is not transformer:  # FSDP (use_orig_params) hands back its own views of the parameters
        params = [p for p in wrapped.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=settings.lr, weight_decay=settings.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: cosine_with_warmup(s, settings.warmup_steps, settings.steps, settings.min_lr_ratio)
    )
    if resumed is not None:
        extra = torch.load(resumed / OPTIM_FILE, weights_only=True)
        _load_optimizer(wrapped, optimizer, extra)
        scheduler.load_state_dict(extra["scheduler"])

    # 3. Steps.
    last: dict = {}
    stream = batches.stream(*position)
    while step < settings.steps:
        epoch, done, positions = next(stream)
        x0, context = batches.read(positions)
        generator = step_generator(settings.seed, rank, step)
        sigmas = sample_sigmas(len(positions), generator, settings.timestep_scheme, settings.shift)
        noise = torch.randn(x0.shape, generator=generator)
        weights = loss_weights(sigmas, settings.loss_weighting, settings.shift)
        text = text_one.expand(len(positions), -1, -1)
        loss = flow_matching_loss(
            wrapped,
            x0.to(device),
            context.to(device),
            text,
            sigmas.to(device),
            noise.to(device),
            weights.to(device),
            autocast_dtype,
        )
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if settings.grad_clip > 0 and _is_fsdp(wrapped):
            wrapped.clip_grad_norm_(settings.grad_clip)  # the norm over all shards
        elif settings.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, settings.grad_clip)
        optimizer.step()
        scheduler.step()
        step += 1
        last = {"loss": float(loss.detach()), "sigma": float(sigmas.mean()), "lr": scheduler.get_last_lr()[0]}
        if rank == 0 and (step % settings.log_every == 0 or step == settings.steps or step == 1):
            log(step, last)
        if step % settings.checkpoint_every == 0 or step == settings.steps or step == stop_at:
            vace_state, optim_state = _gather_state(wrapped, optimizer, scheduler)
            if rank == 0:
                save_checkpoint(
                    out_dir,
                    transformer,
                    vace_state,
                    optim_state,
                    step,
                    (epoch, done),
                    config_hash,
                    last,
                    {"probe_start": probe_start},
                )
            barrier()
            if os.environ.get(CRASH_AT_STEP_ENV) == str(step):
                os._exit(137)  # what kill -9 leaves: this step's checkpoint, nothing after
        if step == stop_at:
            return {"step": step, "losses": last, "stopped": True, "parameters": counts}
    probe_end = probe_loss(wrapped, batches, text_one, device, autocast_dtype, settings.seed)  # every rank (FSDP)
    return {"step": step, "losses": last, "probe_start": probe_start, "probe_end": probe_end, "parameters": counts}
