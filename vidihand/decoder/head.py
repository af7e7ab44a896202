"""Mixed-projection head (supplementary "Mixed-Projection Head" and "Camera-Translation Head").

Two branches read the fused hand tokens Q~hand [B, F_lat, 2, C]:
  * visibility: gradient-detached input -> 1 decoder layer -> MLP(128) -> on-screen logit,
    linearly interpolated to video frames;
  * regression: 2 decoder layers -> temporal upsampler -> two-layer MLPs (hidden 256) for the
    6D global orientation, 15 6D joint rotations, 10 betas and the log-depth zeta (t^z = exp zeta).
The decoder layers cross-attend to the frame's tokens X_l (the visibility branch to a detached
copy), exactly like the hand-token branch.
The in-plane shift (t^x, t^y) is not regressed: `solve_translation` fits it in closed form
(vidihand.hands.geometry.solve_inplane_translation) to the refined heatmap anchors.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from vidihand.decoder.config import DecoderConfig
from vidihand.decoder.hand_branch import DecoderLayer, run_decoder_layers
from vidihand.decoder.upsampler import TemporalUpsampler, interpolate_to_frames
from vidihand.hands.geometry import matrix_to_rot6d, rot6d_to_matrix, solve_inplane_translation

NUM_HAND_JOINT_ROTATIONS = 15


def two_layer_mlp(width: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, out))


class MixedProjectionHead(nn.Module):
    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        self.cfg = cfg
        c = cfg.width
        layer = lambda: DecoderLayer(c, cfg.num_heads, cfg.ffn_dim)  # noqa: E731
        # Visibility branch
        self.vis_layers = nn.ModuleList([layer() for _ in range(cfg.vis_layers)])
        self.vis_mlp = two_layer_mlp(c, cfg.vis_hidden, 1)
        # Regression branch
        self.reg_layers = nn.ModuleList([layer() for _ in range(cfg.reg_layers)])
        self.upsampler = TemporalUpsampler(c, cfg.upsample_kernel, cfg.mixer_kernel, cfg.frames_per_latent)
        self.orient_mlp = two_layer_mlp(c, cfg.reg_hidden, 6)
        self.pose_mlp = two_layer_mlp(c, cfg.reg_hidden, 6 * NUM_HAND_JOINT_ROTATIONS)
        self.betas_mlp = two_layer_mlp(c, cfg.reg_hidden, cfg.num_betas)
        self.depth_mlp = two_layer_mlp(c, cfg.reg_hidden, 1)
        # Ablation "w/o Mixed-Projection solve": (t^x, t^y) regressed freely, in metres.
        self.transl_xy_mlp = None if cfg.mixed_projection else two_layer_mlp(c, cfg.reg_hidden, 2)
        self.reset_output_biases()

    @torch.no_grad()
    def reset_output_biases(self) -> None:
        """Start at the identity rotations (flat hand, camera-aligned wrist) and a plausible
        egocentric depth; the random last-layer weights then add small perturbations."""
        identity6d = matrix_to_rot6d(torch.eye(3, device=self.orient_mlp[-1].bias.device))
        self.orient_mlp[-1].bias.copy_(identity6d)
        self.pose_mlp[-1].bias.copy_(identity6d.repeat(NUM_HAND_JOINT_ROTATIONS))
        self.depth_mlp[-1].bias.fill_(math.log(self.cfg.depth_init_m))
        if self.transl_xy_mlp is not None:
            nn.init.zeros_(self.transl_xy_mlp[-1].bias)

    def forward(self, q_hand: torch.Tensor, tokens: torch.Tensor, num_frames: int) -> dict[str, torch.Tensor]:
        """q_hand [B, F, 2, C], tokens [B, F, N, C] -> per-frame outputs (T = num_frames):
        vis_logit [B,T,2], vis_logit_latent [B,F,2], global_orient [B,T,2,3,3],
        hand_pose [B,T,2,15,3,3], betas [B,T,2,10], log_depth [B,T,2], (transl_xy [B,T,2,2])."""
        fpl = self.cfg.frames_per_latent
        # 1. Visibility: detached so the dominant regression gradients cannot swamp it.
        vis = run_decoder_layers(self.vis_layers, q_hand.detach(), tokens.detach())
        vis_latent = self.vis_mlp(vis)[..., 0]  # [B, F, 2]
        out = {
            "vis_logit_latent": vis_latent,
            "vis_logit": interpolate_to_frames(vis_latent, num_frames, fpl, dim=1),
        }
        # 2. Regression tokens, upsampled to video frames before the MLPs.
        reg = run_decoder_layers(self.reg_layers, q_hand, tokens)
        reg = self.upsampler(reg, num_frames)  # [B, T, 2, C]
        b, t, s, _ = reg.shape
        # 3. MANO parameters: 6D -> Gram-Schmidt rotation matrices. Everything geometric from
        # here on is float32 even under autocast: MANO and the solve are too sensitive for bf16.
        out["global_orient"] = rot6d_to_matrix(self.orient_mlp(reg).float())
        pose6d = self.pose_mlp(reg).float().reshape(b, t, s, NUM_HAND_JOINT_ROTATIONS, 6)
        out["hand_pose"] = rot6d_to_matrix(pose6d)
        out["betas"] = self.betas_mlp(reg).float()
        out["log_depth"] = self.depth_mlp(reg)[..., 0].float()
        if self.transl_xy_mlp is not None:
            out["transl_xy"] = self.transl_xy_mlp(reg).float()
        out["vis_logit_latent"] = vis_latent.float()
        out["vis_logit"] = out["vis_logit"].float()
        return out


def inference_solve_mask(
    joints_rel: torch.Tensor,
    anchors_px: torch.Tensor,
    tz: torch.Tensor,
    image_size: torch.Tensor,
    min_depth: float = 0.05,
) -> torch.Tensor:
    """Inference gate of the in-plane solve, from predictions only: a joint enters when its
    refined anchor lies in the image, [0, W) x [0, H), and its depth Z_j + t^z exceeds min_depth.

    joints_rel [..., J, 3], anchors_px [..., J, 2], tz [...], image_size [..., 2] (width, height)
    -> mask [..., J] bool.
    """
    size = image_size.to(anchors_px.dtype)[..., None, :]
    inside = ((anchors_px >= 0) & (anchors_px < size)).all(-1)
    in_front = (joints_rel[..., 2] + tz[..., None]) > min_depth
    return inside & in_front


def solve_translation(
    joints_rel: torch.Tensor,
    anchors_px: torch.Tensor,
    tz: torch.Tensor,
    intrinsics: torch.Tensor,
    mask: torch.Tensor,
    min_depth: float = 0.05,
) -> torch.Tensor:
    """Assemble t = (t^x, t^y, t^z) with the closed-form in-plane solve.

    joints_rel [..., J, 3], anchors_px [..., J, 2], tz [...], intrinsics [..., 4], mask [..., J]
    -> transl [..., 3].
    A hand with no joint in the mask (entirely off-screen anchors) falls back to every joint in
    front of the camera, so its translation still follows its anchors instead of snapping to
    the optical axis; where even that set is empty the geometry solve returns (0, 0).
    """
    mask = mask.bool()
    fallback = (joints_rel[..., 2] + tz[..., None]) > min_depth
    mask = torch.where(mask.any(-1, keepdim=True), mask, fallback)
    t_xy = solve_inplane_translation(joints_rel, anchors_px, tz, intrinsics, mask)
    return torch.cat([t_xy, tz[..., None]], dim=-1)
