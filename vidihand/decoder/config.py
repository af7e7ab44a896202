"""Hyper-parameters of the dual-branch hand decoder (paper supplementary, "Decoder Architecture").

One dataclass holds every width, depth and switch; `paper()` is the published decoder and
`tiny()` a CPU-sized one for the embedded demo. The four component ablations of the paper's
decoder-ablation table are plain booleans here, so an ablation run is a config override.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any


@dataclass(frozen=True)
class DecoderConfig:
    # -- input and token geometry --------------------------------------------------------
    in_channels: int = 1536  # DiT hidden size C (Wan2.1-VACE-1.3B)
    width: int = 512  # decoder width h
    patch_px: int = 16  # pixels per token side: VAE x8 times DiT patch x2
    # Reference grid (H_pat, W_pat) of the learned spatial table: 480x672 px (ARCTIC). Not a limit:
    # every other grid (portrait, 16:9 = 30x54, 21:9) interpolates the table, see tokenizer.py.
    max_grid_hw: tuple[int, int] = (30, 42)
    max_latent_frames: int = 21  # F_lat of an 81-frame clip
    frames_per_latent: int = 4  # Wan VAE: 4k+1 frames -> k+1 latents

    # -- attention blocks ----------------------------------------------------------------
    num_heads: int = 8  # "every multi-head attention layer uses eight heads"
    ffn_dim: int = 2048
    hand_layers: int = 4  # shared transformer-decoder layers of the hand-token branch
    query_offset: float = 1.0  # magnitude of the two slot queries' distinct initial offsets

    # -- ray-space positional encoding ----------------------------------------------------
    ray_bands: int = 8  # frequencies 2^0 .. 2^7
    ray_hidden: int = 512

    # -- joint-heatmap branch / fusion ------------------------------------------------------
    num_joints: int = 21
    offset_hidden: int = 256  # not given by the paper; same width as the regression MLPs

    # -- mixed-projection head -------------------------------------------------------------
    vis_layers: int = 1
    vis_hidden: int = 128
    reg_layers: int = 2
    reg_hidden: int = 256
    num_betas: int = 10
    depth_init_m: float = 0.5  # initial depth exp(zeta) for an egocentric hand, metres
    min_solve_depth_m: float = 0.05  # inference gate of the in-plane solve: z_j > 0.05 m

    # -- temporal upsampler ------------------------------------------------------------------
    upsample_kernel: int = 5
    mixer_kernel: int = 7

    # -- component ablations (paper Tab. "Decoder-component ablation") -------------------
    ray_pe: bool = True  # False: "w/o ray-space PE"
    heatmap_branch: bool = True  # False: "w/o Joint-Heatmap Branch" (direct 2D regression)
    fusion: bool = True  # False: "w/o Hand-Joint Fusion"
    mixed_projection: bool = True  # False: "w/o Mixed-Projection solve" (free t_xy regression)
    # Where h_off refines the 2D anchors: "frame" (the paper, tex:172-177: P_final_t = P_init_t +
    # h_off(Q~joint_t) after temporal upsampling to video frames) or "latent" (the earlier path:
    # refine per latent frame, then interpolate the refined anchors), kept as an ablation.
    anchor_offset_rate: str = "frame"

    def __post_init__(self) -> None:
        if self.width % self.num_heads != 0:
            raise ValueError(
                f"DecoderConfig: width={self.width} is not divisible by num_heads={self.num_heads}; "
                "pick a width that is a multiple of the head count."
            )
        if self.upsample_kernel % 2 == 0 or self.mixer_kernel % 2 == 0:
            raise ValueError("DecoderConfig: temporal kernels must be odd so that frames stay centred.")
        if len(self.max_grid_hw) != 2 or min(self.max_grid_hw) < 1:
            raise ValueError(f"DecoderConfig: max_grid_hw must be two positive ints, got {self.max_grid_hw}.")
        if self.anchor_offset_rate not in ("frame", "latent"):
            raise ValueError(
                f"DecoderConfig: anchor_offset_rate must be 'frame' or 'latent', got {self.anchor_offset_rate!r}."
            )
        for name in ("hand_layers", "vis_layers", "reg_layers", "max_latent_frames", "frames_per_latent"):
            if getattr(self, name) < 1:
                raise ValueError(f"DecoderConfig: {name} must be >= 1, got {getattr(self, name)}.")

    # -- presets ----------------------------------------------------------------------------
    @classmethod
    def paper(cls, **overrides: Any) -> DecoderConfig:
        """The published decoder: about 37 M parameters at C=1536 (see `count_parameters`)."""
        return cls(**overrides)

    @classmethod
    def tiny(cls, in_channels: int = 64, **overrides: Any) -> DecoderConfig:
        """Same structure, CPU-sized widths, for the embedded demo and tests."""
        base = dict(
            in_channels=in_channels,
            width=64,
            max_grid_hw=(8, 8),
            num_heads=4,
            ffn_dim=128,
            hand_layers=2,
            ray_hidden=64,
            offset_hidden=64,
            vis_hidden=32,
            reg_layers=1,
            reg_hidden=64,
            query_offset=1.0,
        )
        base.update(overrides)
        return cls(**base)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> DecoderConfig:
        if name == "paper":
            return cls.paper(**overrides)
        if name == "tiny":
            return cls.tiny(**overrides)
        raise ValueError(f"Unknown decoder preset {name!r}; choose 'paper' or 'tiny'.")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> DecoderConfig:
        """Build from a plain dict (e.g. a resolved Hydra group); `preset` picks the base."""
        values = dict(values)
        preset = values.pop("preset", None)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"DecoderConfig: unknown keys {unknown}; known keys are {sorted(known)}.")
        if "max_grid_hw" in values:
            values["max_grid_hw"] = tuple(int(v) for v in values["max_grid_hw"])
        if preset is None:
            return cls(**values)
        return cls.preset(preset, **values)

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["max_grid_hw"] = list(self.max_grid_hw)
        return out
