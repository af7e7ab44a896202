"""Spatio-temporal tokenization (paper eq. "tokenizer"; supplementary "Ray-Space Positional Encoding").

    X_l = LN(F_l W_F^T) + P_sp + P_tmp_l + g_ray(Gamma(K))

The feature grid maps to pixels through the Wan VAE (x8) and the DiT patch (x2): one token covers
`patch_px` = 16 pixels of the *padded* frame, and the intrinsics K are those of the padded frame
(padding is right/bottom, so it does not move the principal point).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from vidihand.decoder.config import DecoderConfig


def token_pixel_centres(grid_hw: tuple[int, int], patch_px: int, device=None, dtype=None):
    """Pixel coordinates of token centres.

    u_px = (j + 0.5) * W_img / W_pat with W_img = patch_px * W_pat, i.e. (j + 0.5) * patch_px.

    Returns:
        u: [W_pat]  v: [H_pat]   (pixels, no half-pixel shift beyond the token centre)
    """
    h, w = grid_hw
    u = (torch.arange(w, device=device, dtype=dtype) + 0.5) * patch_px
    v = (torch.arange(h, device=device, dtype=dtype) + 0.5) * patch_px
    return u, v


def ray_angles(intrinsics: torch.Tensor, grid_hw: tuple[int, int], patch_px: int):
    """Azimuth and elevation of the camera ray through every token centre.

    alpha = atan((u_px - cx) / fx),  eta = atan((v_px - cy) / fy)

    Args:
        intrinsics: [B, 4] (fx, fy, cx, cy) of the padded frames, pixels.

    Returns:
        alpha, eta: [B, H_pat, W_pat] radians.
    """
    u, v = token_pixel_centres(grid_hw, patch_px, intrinsics.device, intrinsics.dtype)
    fx, fy, cx, cy = intrinsics.unbind(-1)  # each [B]
    alpha = torch.atan((u[None, :] - cx[:, None]) / fx[:, None])  # [B, W]
    eta = torch.atan((v[None, :] - cy[:, None]) / fy[:, None])  # [B, H]
    h, w = grid_hw
    return alpha[:, None, :].expand(-1, h, w), eta[:, :, None].expand(-1, h, w)


def sinusoidal_ray_encoding(alpha: torch.Tensor, eta: torch.Tensor, num_bands: int) -> torch.Tensor:
    """Gamma(K): [sin(w a), cos(w a), sin(w e), cos(w e)] for w in {2^0 .. 2^(bands-1)}.

    Args:
        alpha, eta: [...] radians.

    Returns:
        [..., 4 * num_bands], grouped per frequency in the order above.
    """
    omega = 2.0 ** torch.arange(num_bands, device=alpha.device, dtype=alpha.dtype)  # [bands]
    a = alpha[..., None] * omega  # [..., bands]
    e = eta[..., None] * omega
    code = torch.stack([a.sin(), a.cos(), e.sin(), e.cos()], dim=-1)  # [..., bands, 4]
    return code.flatten(-2)


class RayPositionalEncoding(nn.Module):
    """g_ray: two-layer MLP (GELU) lifting Gamma(K) to token width; zero-initialised output so
    the positional code starts as the learned spatial code alone."""

    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        self.num_bands = cfg.ray_bands
        self.patch_px = cfg.patch_px
        self.mlp = nn.Sequential(
            nn.Linear(4 * cfg.ray_bands, cfg.ray_hidden), nn.GELU(), nn.Linear(cfg.ray_hidden, cfg.width)
        )
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, intrinsics: torch.Tensor, grid_hw: tuple[int, int]) -> torch.Tensor:
        """intrinsics [B, 4] -> per-sample code [B, H_pat * W_pat, width]."""
        # Angles in float32 even under autocast: atan of small pixel offsets loses bits in bf16.
        alpha, eta = ray_angles(intrinsics.float(), grid_hw, self.patch_px)
        code = sinusoidal_ray_encoding(alpha, eta, self.num_bands)  # [B, H, W, 4*bands]
        return self.mlp(code.flatten(1, 2))


def resize_spatial_table(table: torch.Tensor, grid_hw: tuple[int, int]) -> torch.Tensor:
    """One learned table [width, H_ref, W_ref] serves every grid by bilinear interpolation.

    The table is a code over the frame's extent, sampled at the reference grid (`max_grid_hw`):
    a token's learned spatial code depends on its relative position in the frame, so a narrower
    grid (portrait, 4:3) and a wider one (16:9 at 30 x 54, 21:9) both read it by interpolation
    (identity at the reference grid). Absolute camera geometry comes from the ray code g_ray,
    which is computed at the actual grid. Returns [H * W, width].
    """
    h, w = grid_hw
    if (h, w) != tuple(table.shape[-2:]):
        table = F.interpolate(table[None], size=(h, w), mode="bilinear", align_corners=False)[0]
    return table.flatten(1).transpose(0, 1)


def resize_temporal_table(table: torch.Tensor, num_latents: int) -> torch.Tensor:
    """[F_max, width] -> [num_latents, width] by linear interpolation (identity at F_max)."""
    if num_latents != table.shape[0]:
        table = F.interpolate(table.T[None], size=num_latents, mode="linear", align_corners=False)[0].T
    return table


class SpatioTemporalTokenizer(nn.Module):
    """Features [B, C, F_lat, H_pat, W_pat] + intrinsics [B, 4] -> tokens [B, F_lat, H*W, width]."""

    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        self.cfg = cfg
        self.proj = nn.Linear(cfg.in_channels, cfg.width)  # W_F
        self.norm = nn.LayerNorm(cfg.width)
        h_max, w_max = cfg.max_grid_hw
        self.spatial_pe = nn.Parameter(torch.randn(cfg.width, h_max, w_max) * 0.02)
        self.temporal_pe = nn.Parameter(torch.randn(cfg.max_latent_frames, cfg.width) * 0.02)
        self.ray_pe = RayPositionalEncoding(cfg) if cfg.ray_pe else None

    def check_grid(self, features: torch.Tensor) -> None:
        """Any spatial grid is accepted (the spatial table interpolates); the latent frame count
        is bounded by the temporal table, which is only ever shortened."""
        if features.ndim != 5 or features.shape[1] != self.cfg.in_channels:
            raise ValueError(
                f"decoder input must be [B, C={self.cfg.in_channels}, F_lat, H_pat, W_pat]; got "
                f"{tuple(features.shape)}. Check that decoder.in_channels matches the backbone hidden size."
            )
        _, _, f, h, w = features.shape
        if min(f, h, w) < 1:
            raise ValueError(f"feature grid (F_lat={f}, H_pat={h}, W_pat={w}) is empty.")
        if f > self.cfg.max_latent_frames:
            raise ValueError(
                f"feature clip has F_lat={f} latent frames, more than the decoder's temporal table "
                f"(max_latent_frames={self.cfg.max_latent_frames}); use segments of at most "
                f"{self.cfg.frames_per_latent * (self.cfg.max_latent_frames - 1) + 1} frames."
            )

    def forward(self, features: torch.Tensor, intrinsics: torch.Tensor) -> torch.Tensor:
        self.check_grid(features)
        b, _, f, h, w = features.shape
        if not torch.is_autocast_enabled(features.device.type):
            # The feature cache stores float16; outside autocast, compute in the weights' dtype.
            features = features.to(self.proj.weight.dtype)
        # 1. Project channels: [B, C, F, H, W] -> [B, F, H*W, C] -> LN(F W_F^T)
        x = features.permute(0, 2, 3, 4, 1).reshape(b, f, h * w, -1)
        x = self.norm(self.proj(x))
        # 2. Learned spatial (per token) and temporal (per latent frame) codes
        x = x + resize_spatial_table(self.spatial_pe, (h, w))[None, None]
        x = x + resize_temporal_table(self.temporal_pe, f)[None, :, None]
        # 3. Camera-aware code, per sample because intrinsics differ within a batch
        if self.ray_pe is not None:
            x = x + self.ray_pe(intrinsics, (h, w)).to(x.dtype)[:, None]
        return x
