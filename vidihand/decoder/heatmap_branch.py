"""Joint-heatmap branch (paper eq. "heatmap-branch") and the anchor offset network.

    A_l = softmax(H_l),   P_init_l = A_l x_grid,   Q_joint_l = A_l X_l

2D joints live in normalised [0, 1] coordinates of the *padded* frame: x = u / (patch_px W_pat),
y = v / (patch_px H_pat), so token (i, j) has its centre at ((j + 0.5) / W_pat, (i + 0.5) / H_pat).
"""

from __future__ import annotations

import torch
from torch import nn

from vidihand.decoder.config import DecoderConfig
from vidihand.decoder.hand_branch import NUM_SLOTS


def token_grid_xy(grid_hw: tuple[int, int], device=None, dtype=None) -> torch.Tensor:
    """Normalised centres of the tokens in row-major (i, j) order: [H*W, 2] as (x, y)."""
    h, w = grid_hw
    y = (torch.arange(h, device=device, dtype=dtype) + 0.5) / h
    x = (torch.arange(w, device=device, dtype=dtype) + 0.5) / w
    yy, xx = torch.meshgrid(y, x, indexing="ij")
    return torch.stack([xx, yy], dim=-1).reshape(h * w, 2)


def soft_argmax(logits: torch.Tensor, grid_hw: tuple[int, int]):
    """Spatial softmax and its expectation over token centres.

    Args:
        logits: [..., H*W]

    Returns:
        attention [..., H*W] (sums to 1), anchors [..., 2] in normalised (x, y).
    """
    attention = logits.softmax(dim=-1)
    grid = token_grid_xy(grid_hw, logits.device, attention.dtype)
    return attention, attention @ grid


class JointHeatmapBranch(nn.Module):
    """tokens [B, F, N, width] -> heatmap logits, initial anchors and pooled joint descriptors."""

    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        self.num_joints = cfg.num_joints
        # 1x1 conv: per slot, J joint logit maps.
        self.heatmap = nn.Conv2d(cfg.width, NUM_SLOTS * cfg.num_joints, kernel_size=1)

    def forward(self, tokens: torch.Tensor, grid_hw: tuple[int, int]):
        """Returns
        logits  [B, F, 2, J, H, W]
        p_init  [B, F, 2, J, 2]      normalised (x, y) anchors
        q_joint [B, F, 2, J, width]  softmax-pooled descriptors
        """
        b, f, n, c = tokens.shape
        h, w = grid_hw
        grid = tokens.reshape(b * f, h, w, c).permute(0, 3, 1, 2)  # [B*F, width, H, W]
        logits = self.heatmap(grid).reshape(b, f, NUM_SLOTS, self.num_joints, h * w)
        attention, p_init = soft_argmax(logits, grid_hw)
        # Q_joint = A X : [B,F,2,J,N] x [B,F,N,C] -> [B,F,2,J,C]
        q_joint = torch.einsum("bfsjn,bfnc->bfsjc", attention, tokens)
        return logits.reshape(b, f, NUM_SLOTS, self.num_joints, h, w), p_init, q_joint


class DirectJointRegression(nn.Module):
    """Ablation "w/o Joint-Heatmap Branch": no heatmap, no soft-argmax, no spatial pooling.

    Joint descriptors are learned per-(slot, joint) embeddings plus the frame's mean token (so
    they still see the image, but not *where*); the anchor is the image centre, and the 2D joints
    are then regressed by the offset network from the (fused) descriptors. Keeping the joint
    stream lets fusion and the mixed-projection solve run unchanged, so the ablation removes
    exactly one component.
    """

    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        self.num_joints = cfg.num_joints
        self.joint_embed = nn.Parameter(torch.randn(NUM_SLOTS, cfg.num_joints, cfg.width) * 0.02)

    def forward(self, tokens: torch.Tensor, grid_hw: tuple[int, int]):
        b, f, _, c = tokens.shape
        q_joint = self.joint_embed.to(tokens.dtype)[None, None] + tokens.mean(dim=2)[:, :, None, None]
        p_init = torch.full((b, f, NUM_SLOTS, self.num_joints, 2), 0.5, device=tokens.device, dtype=tokens.dtype)
        return None, p_init, q_joint


class AnchorOffset(nn.Module):
    """h_off: per-joint 2D offset from the fused joint descriptors; zero-initialised last layer so
    P_final = P_init at initialisation."""

    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(cfg.width, cfg.offset_hidden), nn.GELU(), nn.Linear(cfg.offset_hidden, 2))
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, q_joint: torch.Tensor) -> torch.Tensor:
        """[..., width] -> [..., 2] normalised offsets."""
        return self.mlp(q_joint)


def heatmap_representable(points: torch.Tensor, grid_hw: tuple[int, int]) -> torch.Tensor:
    """M^dir gate: is a normalised 2D point inside the range a soft-argmax over token centres can
    express, i.e. the convex hull [0.5/W, 1-0.5/W] x [0.5/H, 1-0.5/H] of the centres?

    The paper names this "heatmap-representable range" without numbers; the hull is the exact
    set of values P_init can take, so joints in the outer half-token border are left to the
    reprojection loss. points [..., 2] (x, y) -> [...] bool.
    """
    h, w = grid_hw
    lo = points.new_tensor([0.5 / w, 0.5 / h])
    hi = points.new_tensor([1.0 - 0.5 / w, 1.0 - 0.5 / h])
    return ((points >= lo) & (points <= hi)).all(-1)
