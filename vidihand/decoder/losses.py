"""Decoder training objective: the ten weighted terms of the supplementary's loss table.

    L_dec = 0.2 L_orient + 0.2 L_pose + 0.1 L_shape + 3.0 L_trans + 2.0 L_3D + 1.0 L_reproj
          + 2.0 L_2D + 0.5 L_vis + 0.3 L_acc + 0.05 L_shape_con

Masks (per frame t, slot s, joint j):
  M      = presence and any joint on screen (the on-screen visibility target e*, too)
  M_proj = ground-truth joint has z > 0.01 m and projects into the unpadded image
  M_dir  = M_proj and the ground-truth 2D joint lies in the heatmap-representable range
  M_tri  = M at t-1, t and t+1
MANO-parameter terms (orient, pose, shape) additionally need `has_mano` (EgoDex-like
joint-only labels have none). Every masked mean divides by max(count, 1) over the whole batch,
masked entries are replaced (not multiplied) by zero, and non-finite placeholders of missing
labels are zeroed before use (Targets.finite), so they leak into neither loss nor gradient.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import torch
import torch.nn.functional as F

from vidihand.decoder.heatmap_branch import heatmap_representable
from vidihand.decoder.model import DecoderOutput
from vidihand.hands.geometry import project_points

LOSS_TERMS = ("orient", "pose", "shape", "trans", "joints3d", "reproj", "joints2d", "vis", "acc", "shape_con")
PAPER_WEIGHTS = {
    "orient": 0.2,
    "pose": 0.2,
    "shape": 0.1,
    "trans": 3.0,
    "joints3d": 2.0,
    "reproj": 1.0,
    "joints2d": 2.0,
    "vis": 0.5,
    "acc": 0.3,
    "shape_con": 0.05,
}
ONSCREEN_MIN_DEPTH = 0.01  # metres: the evaluator's on-screen rule (vidihand/evaluation/metrics.py: Z_MIN)


# ------------------------------------------------------------------------------- targets


@dataclass
class Targets:
    """Ground truth per frame t and slot s (0 left, 1 right), B clips of T frames.

    presence:        [B, T, 2] bool  an annotated hand exists for (t, s)
    joints3d:        [B, T, 2, 21, 3] camera frame, metres, OpenPose order
    joints2d:        [B, T, 2, 21, 2] projections normalised by the *padded* frame size (W, H)
    joints_onscreen: [B, T, 2, 21] bool  M_proj (z > 0.01 m, inside the unpadded image)
    global_orient:   [B, T, 2, 3, 3]
    hand_pose:       [B, T, 2, 15, 3, 3] relative to the flat hand
    betas:           [B, T, 2, 10]
    transl:          [B, T, 2, 3] camera-frame wrist (= joints3d[..., 0, :])
    has_mano:        [B, T, 2] bool  MANO parameters are valid (False: joint-only labels)
    Entries where `presence` (or `has_mano`) is False may hold anything, NaN included.
    """

    presence: torch.Tensor
    joints3d: torch.Tensor
    joints2d: torch.Tensor
    joints_onscreen: torch.Tensor
    global_orient: torch.Tensor
    hand_pose: torch.Tensor
    betas: torch.Tensor
    transl: torch.Tensor
    has_mano: torch.Tensor

    @property
    def visible(self) -> torch.Tensor:
        """M / e*: [B, T, 2] bool — a present hand with at least one joint on screen."""
        return self.presence.bool() & (self.joints_onscreen.bool() & self.presence.bool()[..., None]).any(-1)

    def finite(self) -> Targets:
        """Non-finite placeholders (NaN for a missing label) replaced by 0. Masking by `where`
        alone is not enough: the backward of |pred - NaN| is 0 * NaN = NaN."""
        return replace(
            self,
            **{
                k: torch.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0) if v.is_floating_point() else v
                for k, v in vars(self).items()
            },
        )

    def to(self, device=None, dtype=None) -> Targets:
        """Move to a device; `dtype` converts the floating fields only (masks stay bool)."""
        return replace(
            self,
            **{k: v.to(device=device, dtype=dtype if v.is_floating_point() else None) for k, v in vars(self).items()},
        )

    @classmethod
    def from_joints(
        cls,
        joints3d: torch.Tensor,
        presence: torch.Tensor,
        intrinsics: torch.Tensor,
        image_size: torch.Tensor,
        padded_wh: tuple[int, int],
        global_orient: torch.Tensor | None = None,
        hand_pose: torch.Tensor | None = None,
        betas: torch.Tensor | None = None,
        has_mano: torch.Tensor | None = None,
    ) -> Targets:
        """Derive the 2D targets and masks from camera-frame joints.

        joints3d [B,T,2,21,3]; presence [B,T,2]; intrinsics [B,4]; image_size [B,2] unpadded
        (width, height) px; padded_wh (W, H) px of the padded frame (= 16 * grid).
        Missing MANO parameters default to identity / zeros with has_mano False.
        """
        b, t = joints3d.shape[:2]
        k = intrinsics[:, None, None, :].to(joints3d.dtype)
        uv = project_points(joints3d, k, z_floor=ONSCREEN_MIN_DEPTH)  # [B,T,2,21,2] px
        size = image_size.to(joints3d.dtype)[:, None, None, None, :]
        onscreen = (joints3d[..., 2] > ONSCREEN_MIN_DEPTH) & ((uv >= 0) & (uv < size)).all(-1)
        onscreen = onscreen & presence.bool()[..., None]
        eye = torch.eye(3, dtype=joints3d.dtype, device=joints3d.device)
        mano_given = global_orient is not None and hand_pose is not None and betas is not None
        if has_mano is None:
            has_mano = presence.bool() if mano_given else torch.zeros_like(presence, dtype=torch.bool)
        return cls(
            presence=presence.bool(),
            joints3d=joints3d,
            joints2d=uv / uv.new_tensor(padded_wh),
            joints_onscreen=onscreen,
            global_orient=global_orient if global_orient is not None else eye.expand(b, t, 2, 3, 3),
            hand_pose=hand_pose if hand_pose is not None else eye.expand(b, t, 2, 15, 3, 3),
            betas=betas if betas is not None else joints3d.new_zeros(b, t, 2, 10),
            transl=joints3d[..., 0, :],
            has_mano=has_mano.bool() & presence.bool(),
        )


def training_solve_mask(targets: Targets, grid_hw: tuple[int, int]) -> torch.Tensor:
    """M_dir [B, T, 2, 21] from ground truth: the training-time gate of the in-plane solve and
    of L_2D (pass it as HandDecoder(..., solve_mask=...))."""
    return (
        targets.joints_onscreen.bool()
        & targets.presence.bool()[..., None]
        & heatmap_representable(targets.joints2d, grid_hw)
    )


# ------------------------------------------------------------------------------- config


@dataclass
class LossConfig:
    """Weights and switches. `enabled[name] = False` drops a term from the total (the loss
    ablation); its value is still reported, without gradient. `rotation_loss = "mse"` replaces
    the geodesic with element-wise MSE on the matrices (the paper's "w/o geodesic" row)."""

    weights: dict[str, float] = field(default_factory=lambda: dict(PAPER_WEIGHTS))
    enabled: dict[str, bool] = field(default_factory=lambda: {k: True for k in LOSS_TERMS})
    rotation_loss: str = "geodesic"
    vis_clip: float = 5.0  # per-sample BCE ceiling
    reproj_min_depth: float = 0.05  # depth clamp before reprojection, metres
    geodesic_eps: float = 1e-6

    def __post_init__(self) -> None:
        for name, table in (("weights", self.weights), ("enabled", self.enabled)):
            unknown = sorted(set(table) - set(LOSS_TERMS))
            if unknown:
                raise ValueError(f"LossConfig.{name}: unknown terms {unknown}; terms are {list(LOSS_TERMS)}.")
        self.weights = {**PAPER_WEIGHTS, **self.weights}
        self.enabled = {**{k: True for k in LOSS_TERMS}, **self.enabled}
        if self.rotation_loss not in ("geodesic", "mse"):
            raise ValueError(f"LossConfig.rotation_loss must be 'geodesic' or 'mse', got {self.rotation_loss!r}.")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> LossConfig:
        """Accepts {weights: {...}, enabled: {...}, disable: [names], rotation_loss, ...}."""
        values = dict(values or {})
        disable = values.pop("disable", []) or []
        enabled = dict(values.pop("enabled", {}) or {})
        for name in disable:
            enabled[name] = False
        return cls(enabled=enabled, **values)


@dataclass
class LossResult:
    total: torch.Tensor  # scalar, sum of weight * term over enabled terms
    terms: dict[str, torch.Tensor]  # unweighted scalar per term (disabled ones detached)


# ------------------------------------------------------------------------------- helpers


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Sum of values where mask, divided by max(count, 1). values and mask broadcast."""
    mask = mask.bool().expand_as(values)
    total = torch.where(mask, values, torch.zeros_like(values)).sum()
    return total / mask.sum().clamp_min(1)


def geodesic_for_training(R_pred: torch.Tensor, R_true: torch.Tensor, eps: float) -> torch.Tensor:
    """arccos((tr(R_pred^T R_true) - 1) / 2) with the cosine kept inside [-1 + eps, 1 - eps].

    vidihand.hands.geometry.geodesic_distance (the metric) clamps to [-1, 1], whose arccos has an
    infinite derivative at a perfect prediction; a small eps keeps training gradients finite
    (value error at zero angle: sqrt(2 eps) ~ 1.4 mrad for eps = 1e-6). [..., 3, 3] -> [...].
    """
    cosine = ((R_pred * R_true).sum(dim=(-1, -2)) - 1.0) / 2.0
    return torch.arccos(cosine.clamp(-1.0 + eps, 1.0 - eps))


# ------------------------------------------------------------------------------- terms


def rotation_error(R_pred, R_true, cfg: LossConfig) -> torch.Tensor:
    if cfg.rotation_loss == "mse":
        return ((R_pred - R_true) ** 2).mean(dim=(-1, -2))
    return geodesic_for_training(R_pred, R_true, cfg.geodesic_eps)


def orient_loss(out: DecoderOutput, tg: Targets, cfg: LossConfig) -> torch.Tensor:
    err = rotation_error(out.global_orient, tg.global_orient, cfg)  # [B,T,2]
    return masked_mean(err, tg.visible & tg.has_mano)


def pose_loss(out: DecoderOutput, tg: Targets, cfg: LossConfig) -> torch.Tensor:
    err = rotation_error(out.hand_pose, tg.hand_pose, cfg)  # [B,T,2,15]
    err = torch.where((tg.visible & tg.has_mano)[..., None], err, torch.zeros_like(err)).mean(-1)  # 1/15 sum_k
    return masked_mean(err, tg.visible & tg.has_mano)


def shape_loss(out: DecoderOutput, tg: Targets, cfg: LossConfig) -> torch.Tensor:
    err = ((out.betas - tg.betas) ** 2).sum(-1)  # ||beta - beta*||^2
    return masked_mean(err, tg.visible & tg.has_mano)


def trans_loss(out: DecoderOutput, tg: Targets, cfg: LossConfig) -> torch.Tensor:
    err = ((out.transl - tg.transl) ** 2).sum(-1)  # ||t - t*||^2
    return masked_mean(err, tg.visible)


def joints3d_loss(out: DecoderOutput, tg: Targets, cfg: LossConfig) -> torch.Tensor:
    err = (out.joints3d - tg.joints3d).abs().sum(-1)  # [B,T,2,21] per-joint L1
    return masked_mean(err, tg.visible[..., None])


def reproj_loss(out: DecoderOutput, tg: Targets, intrinsics: torch.Tensor, cfg: LossConfig) -> torch.Tensor:
    k = intrinsics[:, None, None, :].to(out.joints3d.dtype)
    uv = project_points(out.joints3d, k, z_floor=cfg.reproj_min_depth)  # px, z clamped at 0.05 m
    uv = uv / uv.new_tensor(out.image_wh)  # normalised like the targets
    err = (uv - tg.joints2d).abs().sum(-1)
    return masked_mean(err, tg.joints_onscreen.bool() & tg.presence.bool()[..., None])


def joints2d_loss(out: DecoderOutput, tg: Targets, cfg: LossConfig) -> torch.Tensor:
    err = (out.joints2d - tg.joints2d).abs().sum(-1)
    return masked_mean(err, training_solve_mask(tg, out.grid_hw))


def vis_loss(out: DecoderOutput, tg: Targets, cfg: LossConfig) -> torch.Tensor:
    """BCE on every slot, empty ones included; each per-sample term clipped at cfg.vis_clip."""
    bce = F.binary_cross_entropy_with_logits(out.vis_logit, tg.visible.to(out.vis_logit.dtype), reduction="none")
    return bce.clamp(max=cfg.vis_clip).mean()


def acc_loss(out: DecoderOutput, tg: Targets, cfg: LossConfig) -> torch.Tensor:
    """Second difference of the translation, L1, on triples whose three frames are valid.

    "Valid" is read as M (ground truth on screen) at t-1, t, t+1: the triples that the other
    terms supervise, and a mask that does not depend on the untrained visibility head."""
    t = out.transl
    accel = (t[:, 2:] - 2.0 * t[:, 1:-1] + t[:, :-2]).abs().sum(-1)  # [B, T-2, 2]
    m = tg.visible
    triple = m[:, 2:] & m[:, 1:-1] & m[:, :-2]
    return masked_mean(accel, triple)


def shape_con_loss(out: DecoderOutput, tg: Targets, cfg: LossConfig) -> torch.Tensor:
    """Pull each frame's betas to the per-(clip, slot) mean over valid frames, mean detached."""
    valid = tg.visible[..., None]  # [B, T, 2, 1]
    betas = out.betas
    kept = torch.where(valid, betas, torch.zeros_like(betas))
    mean = kept.sum(1, keepdim=True) / valid.sum(1, keepdim=True).clamp_min(1)  # [B, 1, 2, 10]
    err = ((betas - mean.detach()) ** 2).sum(-1)
    return masked_mean(err, tg.visible)


def decoder_loss(
    out: DecoderOutput, targets: Targets, intrinsics: torch.Tensor, cfg: LossConfig | None = None
) -> LossResult:
    """Total loss and every unweighted term (for logging). intrinsics [B, 4] of the padded frames."""
    cfg = cfg or LossConfig()
    targets = targets.finite()
    fns = {
        "orient": lambda: orient_loss(out, targets, cfg),
        "pose": lambda: pose_loss(out, targets, cfg),
        "shape": lambda: shape_loss(out, targets, cfg),
        "trans": lambda: trans_loss(out, targets, cfg),
        "joints3d": lambda: joints3d_loss(out, targets, cfg),
        "reproj": lambda: reproj_loss(out, targets, intrinsics, cfg),
        "joints2d": lambda: joints2d_loss(out, targets, cfg),
        "vis": lambda: vis_loss(out, targets, cfg),
        "acc": lambda: acc_loss(out, targets, cfg),
        "shape_con": lambda: shape_con_loss(out, targets, cfg),
    }
    terms: dict[str, torch.Tensor] = {}
    total = out.transl.new_zeros(())
    for name in LOSS_TERMS:
        if cfg.enabled[name]:
            terms[name] = fns[name]()
            total = total + cfg.weights[name] * terms[name]
        else:
            with torch.no_grad():
                terms[name] = fns[name]()
    return LossResult(total=total, terms=terms)
