"""The fine-tuning objective: rectified-flow matching, the way Wan and VACE themselves are trained
(docs/paper_map.md), on latents the `encode` stage cached (so the VAE encoder never runs here):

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

Per-sample randomness (sigma, noise) is a pure function of (seed, the sample's offset in its global
batch, step): `step_generator`, so it does not depend on how many ranks share the batch.
"""

from __future__ import annotations

import contextlib
import hashlib
from typing import TYPE_CHECKING

import torch

from vidihand.finetune.settings import LOSS_WEIGHTINGS, TIMESTEP_SCHEMES

if TYPE_CHECKING:
    from vidihand.finetune.data import LatentBatches

PROBE_SIGMAS = (0.25, 0.5, 0.75)  # fixed noise levels of the before/after "probe" loss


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


def step_generator(seed: int, sample: int, step: int) -> torch.Generator:
    """The CPU generator of one (sample offset in the global batch, step): sigma and noise never
    depend on what ran before, nor on the rank that holds the sample."""
    digest = hashlib.sha256(f"vidihand-finetune:{seed}:{sample}:{step}".encode()).digest()
    return torch.Generator(device="cpu").manual_seed(int.from_bytes(digest[:8], "big") & ((1 << 63) - 1))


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
