"""The dual-branch hand decoder, assembled (paper §3.3, supplementary "Decoder Architecture").

    features [B, C, F_lat, H_pat, W_pat] + intrinsics [B, 4] (padded frames)
      -> tokens X                 (tokenizer: LN(F W^T) + P_sp + P_tmp + g_ray(Gamma(K)))
      -> Q_hand [B,F,2,C]         (hand-token branch)       | heatmaps, P_init, Q_joint (joint-heatmap branch)
      -> Q~hand, Q~joint          (mutual fusion)
      -> MANO params, log-depth, visibility per video frame (mixed-projection head + upsampler)
      -> P_final_t = P_init_t + h_off(Q~joint_t) per video frame (anchors and descriptors interpolated)
      -> MANO forward, closed-form (t^x, t^y), camera-frame joints and vertices.

The hand models (left for slot 0, right for slot 1) are fixed geometry, not learned weights: they
are held outside the module tree so the decoder's state_dict (and hence its checkpoint) holds
only the network, and they are moved to the features' device on use.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields

import torch
from torch import nn

from vidihand.decoder.config import DecoderConfig
from vidihand.decoder.fusion import MutualFusion
from vidihand.decoder.hand_branch import NUM_SLOTS, HandTokenBranch
from vidihand.decoder.head import MixedProjectionHead, inference_solve_mask, solve_translation
from vidihand.decoder.heatmap_branch import AnchorOffset, DirectJointRegression, JointHeatmapBranch
from vidihand.decoder.tokenizer import SpatioTemporalTokenizer
from vidihand.decoder.upsampler import interpolate_to_frames, num_video_frames

SLOT_SIDES = ("left", "right")  # slot s -> hand model side (docs/conventions.md)


@dataclass
class DecoderOutput:
    """Per video frame t, per slot s (0 left, 1 right). Units: metres, normalised image coords
    in [0, 1] of the padded frame (x = u / image_wh[0], y = v / image_wh[1])."""

    vis_logit: torch.Tensor  # [B, T, 2] on-screen logit
    global_orient: torch.Tensor  # [B, T, 2, 3, 3] wrist rotation, camera frame
    hand_pose: torch.Tensor  # [B, T, 2, 15, 3, 3] relative to the flat hand
    betas: torch.Tensor  # [B, T, 2, 10]
    log_depth: torch.Tensor  # [B, T, 2] zeta, t^z = exp(zeta)
    transl: torch.Tensor  # [B, T, 2, 3] camera-frame wrist position
    joints_rel: torch.Tensor  # [B, T, 2, 21, 3] root-relative MANO joints
    joints3d: torch.Tensor  # [B, T, 2, 21, 3] camera frame = joints_rel + transl
    vertices: torch.Tensor  # [B, T, 2, 778, 3] camera frame
    joints2d: torch.Tensor  # [B, T, 2, 21, 2] refined anchors P_final, normalised
    joints2d_init: torch.Tensor  # [B, T, 2, 21, 2] soft-argmax anchors P_init, normalised
    solve_mask: torch.Tensor  # [B, T, 2, 21] joints that entered the in-plane solve
    vis_logit_latent: torch.Tensor  # [B, F_lat, 2]
    joints2d_latent: torch.Tensor  # [B, F_lat, 2, 21, 2] P_final at latent rate
    heatmap_logits: torch.Tensor | None  # [B, F_lat, 2, 21, H_pat, W_pat] (None w/o heatmap branch)
    grid_hw: tuple[int, int]  # (H_pat, W_pat)
    image_wh: tuple[int, int]  # padded frame size in pixels (W, H)

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


class HandDecoder(nn.Module):
    def __init__(self, cfg: DecoderConfig, hand_models: Mapping[str, nn.Module] | None = None):
        super().__init__()
        self.cfg = cfg
        self.tokenizer = SpatioTemporalTokenizer(cfg)
        self.hand_branch = HandTokenBranch(cfg)
        self.joint_branch = JointHeatmapBranch(cfg) if cfg.heatmap_branch else DirectJointRegression(cfg)
        self.fusion = MutualFusion(cfg) if cfg.fusion else None
        self.anchor_offset = AnchorOffset(cfg)
        self.head = MixedProjectionHead(cfg)
        # A plain dict is not registered by nn.Module: MANO buffers stay out of state_dict.
        self._hand_models = dict(hand_models) if hand_models is not None else None

    def set_hand_models(self, hand_models: Mapping[str, nn.Module]) -> None:
        self._hand_models = dict(hand_models)

    def num_parameters(self) -> int:
        return count_parameters(self)

    def forward(
        self,
        features: torch.Tensor,
        intrinsics: torch.Tensor,
        num_frames: int | None = None,
        solve_mask: torch.Tensor | None = None,
        image_size: torch.Tensor | None = None,
    ) -> DecoderOutput:
        """Args:
        features:   [B, C, F_lat, H_pat, W_pat] backbone activations.
        intrinsics: [B, 4] (fx, fy, cx, cy) of the padded frames.
        num_frames: T, must be 4 (F_lat - 1) + 1 (default: that value).
        solve_mask: [B, T, 2, 21] training gate of the in-plane solve (M^dir from ground
            truth, see vidihand.decoder.losses.training_solve_mask). None at inference: the gate is
            then computed from predictions (anchor in the image, z_j > 0.05 m).
        image_size: [B, 2] unpadded (width, height) in pixels bounding the inference gate;
            default: the padded frame.
        """
        cfg = self.cfg
        b, _, f, h, w = features.shape
        t = num_video_frames(f, cfg.frames_per_latent) if num_frames is None else num_frames
        intrinsics = intrinsics.to(features.device, torch.float32)
        image_wh = (w * cfg.patch_px, h * cfg.patch_px)

        # 1. Tokens and the two parallel branches (per latent frame)
        tokens = self.tokenizer(features, intrinsics)  # [B, F, N, C]
        q_hand = self.hand_branch(tokens)  # [B, F, 2, C]
        heatmap_logits, p_init, q_joint = self.joint_branch(tokens, (h, w))
        # 2. Mutual fusion, then anchor refinement
        if self.fusion is not None:
            q_hand, q_joint = self.fusion(q_hand, q_joint)
        p_final_latent = (p_init + self.anchor_offset(q_joint)).float()  # [B, F, 2, J, 2]
        # 3. Head at video frame rate
        head = self.head(q_hand, tokens, t)  # float32 outputs
        p_init = p_init.float()
        p_init_frames = interpolate_to_frames(p_init, t, cfg.frames_per_latent, dim=1)
        if cfg.anchor_offset_rate == "frame":
            # The paper (tex:172-177): P_final_t = P_init_t + h_off(Q~joint_t) on video frames. The joint
            # descriptors are brought to frame rate by the upsampler's parameter-free first stage
            # (linear interpolation): the paper names no refinement convolutions for them, and the
            # head's belong to its regression tokens (this keeps the published parameter count).
            q_joint_frames = interpolate_to_frames(q_joint, t, cfg.frames_per_latent, dim=1)
            p_final = p_init_frames + self.anchor_offset(q_joint_frames).float()
        else:  # ablation: refine at latent rate, then interpolate the refined anchors
            p_final = interpolate_to_frames(p_final_latent, t, cfg.frames_per_latent, dim=1)
        with torch.autocast(features.device.type, enabled=False):
            # 4. MANO forward per slot (root-relative)
            joints_rel, verts_rel = self.run_hand_models(head["global_orient"], head["hand_pose"], head["betas"])
            # 5. Translation: regressed depth + closed-form in-plane shift (or free regression)
            tz = head["log_depth"].exp()  # [B, T, 2]
            k = intrinsics.float()[:, None, None, :].expand(b, t, NUM_SLOTS, 4)
            scale = torch.tensor(image_wh, device=features.device, dtype=torch.float32)
            anchors_px = p_final * scale
            if solve_mask is None:
                size = scale if image_size is None else image_size.to(features.device, torch.float32)[:, None, None, :]
                solve_mask = inference_solve_mask(joints_rel, anchors_px, tz, size, cfg.min_solve_depth_m)
            if cfg.mixed_projection:
                transl = solve_translation(joints_rel, anchors_px, tz, k, solve_mask, cfg.min_solve_depth_m)
            else:
                transl = torch.cat([head["transl_xy"], tz[..., None]], dim=-1)
        return DecoderOutput(
            vis_logit=head["vis_logit"],
            global_orient=head["global_orient"],
            hand_pose=head["hand_pose"],
            betas=head["betas"],
            log_depth=head["log_depth"],
            transl=transl,
            joints_rel=joints_rel,
            joints3d=joints_rel + transl[..., None, :],
            vertices=verts_rel + transl[..., None, :],
            joints2d=p_final,
            joints2d_init=p_init_frames,
            solve_mask=solve_mask.bool(),
            vis_logit_latent=head["vis_logit_latent"],
            joints2d_latent=p_final_latent,
            heatmap_logits=heatmap_logits,
            grid_hw=(h, w),
            image_wh=image_wh,
        )

    def run_hand_models(self, global_orient, hand_pose, betas):
        """[B,T,2,3,3], [B,T,2,15,3,3], [B,T,2,10] -> joints [B,T,2,21,3], vertices [B,T,2,778,3],
        root-relative, slot 0 through the left model and slot 1 through the right."""
        if self._hand_models is None:
            raise RuntimeError(
                "HandDecoder has no hand models: construct it with "
                "hand_models=vidihand.hand_model.load_hand_models(path) (or call set_hand_models)."
            )
        b, t = global_orient.shape[:2]
        joints, verts = [], []
        for slot, side in enumerate(SLOT_SIDES):
            # The hand model computes in its inputs' dtype; only its buffers need to be on the device.
            model = self._hand_models[side].to(global_orient.device)
            out = model(
                global_orient[:, :, slot].reshape(b * t, 3, 3),
                hand_pose[:, :, slot].reshape(b * t, 15, 3, 3),
                betas[:, :, slot].reshape(b * t, -1),
            )
            joints.append(out.joints.reshape(b, t, -1, 3))
            verts.append(out.vertices.reshape(b, t, -1, 3))
        return torch.stack(joints, dim=2), torch.stack(verts, dim=2)


def count_parameters(module: nn.Module) -> int:
    """Learned parameters (MANO buffers are not parameters and are not counted)."""
    return sum(p.numel() for p in module.parameters())


def paper_parameter_count(**overrides) -> int:
    """Parameter count of the paper preset, built on the meta device (no memory, no weights)."""
    with torch.device("meta"):
        model = HandDecoder(DecoderConfig.paper(**overrides))
    return count_parameters(model)
