"""Temporal upsampling from latent frames to video frames (supplementary "Mixed-Projection Head").

Wan VAE mapping (docs/conventions.md): T = 4 (F_lat - 1) + 1 frames; latent 0 is frame 0 and latent
l >= 1 covers frames 4l-3 .. 4l. Linear interpolation therefore places latent 0 at frame 0 and
latent l >= 1 at the centre of the frames it covers, 4l - 1.5; frames before the first or after
the last centre take the nearest latent (no extrapolation).

Three stages, as the paper lists them:
  1. linear interpolation to the video frame rate;
  2. residual refinement: Conv1d(k5) -> GELU -> Conv1d(k5), last conv zero-initialised;
  3. a depthwise-separable Conv1d(k7) (depthwise k7 then pointwise 1x1) as a temporal mixer.
Convolutions pad by replicating the edge frames so the clip boundary is not read as zeros.
"""

from __future__ import annotations

import torch
from torch import nn


def num_video_frames(num_latents: int, frames_per_latent: int = 4) -> int:
    return frames_per_latent * (num_latents - 1) + 1


def latent_frame_centres(num_latents: int, frames_per_latent: int = 4, device=None, dtype=None) -> torch.Tensor:
    """Frame-index position of each latent: [0, 4l - 1.5 for l >= 1] -> [F_lat]."""
    idx = torch.arange(num_latents, device=device, dtype=dtype)
    centres = frames_per_latent * idx - (frames_per_latent - 1) / 2.0
    centres[0] = 0.0
    return centres


def latent_to_frame_weights(num_latents: int, num_frames: int, frames_per_latent: int = 4, device=None, dtype=None):
    """Linear-interpolation matrix W [T, F_lat]: video = W @ latent (rows sum to 1)."""
    expected = num_video_frames(num_latents, frames_per_latent)
    if num_frames != expected:
        raise ValueError(
            f"{num_latents} latent frames decode to {expected} video frames (T = {frames_per_latent}(F_lat-1)+1), "
            f"not {num_frames}; check the segment length and the feature cache."
        )
    # Built in float32 whatever the caller's dtype: frame indices and fractions like 0.875 must
    # be exact, which bfloat16 cannot promise beyond a few dozen frames.
    weights = torch.zeros(num_frames, num_latents, device=device, dtype=torch.float32)
    if num_latents == 1:
        weights[:, 0] = 1.0
        return weights.to(dtype or torch.float32)
    centres = latent_frame_centres(num_latents, frames_per_latent, device, torch.float32)
    t = torch.arange(num_frames, device=device, dtype=torch.float32)
    hi = torch.searchsorted(centres, t, right=True).clamp(1, num_latents - 1)  # first centre > t
    lo = hi - 1
    frac = ((t - centres[lo]) / (centres[hi] - centres[lo])).clamp(0.0, 1.0)
    rows = torch.arange(num_frames, device=device)
    weights[rows, lo] += 1.0 - frac
    weights[rows, hi] += frac
    return weights.to(dtype or torch.float32)


def interpolate_to_frames(x: torch.Tensor, num_frames: int, frames_per_latent: int = 4, dim: int = 1) -> torch.Tensor:
    """Linearly interpolate any tensor along its latent axis `dim` (F_lat -> T)."""
    weights = latent_to_frame_weights(x.shape[dim], num_frames, frames_per_latent, x.device, x.dtype)
    moved = x.movedim(dim, -1)  # [..., F_lat]
    return (moved @ weights.T).movedim(-1, dim)


class TemporalUpsampler(nn.Module):
    """[B, F_lat, S, C] latent-rate tokens -> [B, T, S, C] frame-rate tokens."""

    def __init__(self, width: int, refine_kernel: int = 5, mixer_kernel: int = 7, frames_per_latent: int = 4):
        super().__init__()
        self.frames_per_latent = frames_per_latent
        pad_r, pad_m = refine_kernel // 2, mixer_kernel // 2
        self.refine = nn.Sequential(
            nn.Conv1d(width, width, refine_kernel, padding=pad_r, padding_mode="replicate"),
            nn.GELU(),
            nn.Conv1d(width, width, refine_kernel, padding=pad_r, padding_mode="replicate"),
        )
        nn.init.zeros_(self.refine[-1].weight)
        nn.init.zeros_(self.refine[-1].bias)
        self.mixer = nn.Sequential(
            nn.Conv1d(width, width, mixer_kernel, padding=pad_m, padding_mode="replicate", groups=width),
            nn.Conv1d(width, width, kernel_size=1),
        )

    def forward(self, tokens: torch.Tensor, num_frames: int) -> torch.Tensor:
        b, f, s, c = tokens.shape
        # 1. Linear interpolation: [B, F, S, C] -> [B*S, C, T]
        x = tokens.permute(0, 2, 3, 1).reshape(b * s, c, f)
        x = interpolate_to_frames(x, num_frames, self.frames_per_latent, dim=-1)
        # 2. Zero-initialised residual refinement
        x = x + self.refine(x)
        # 3. Depthwise-separable temporal mixer
        x = self.mixer(x)
        return x.reshape(b, s, c, num_frames).permute(0, 3, 1, 2)
