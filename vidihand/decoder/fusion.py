"""Mutual hand-joint fusion (paper eq. "xattn"): one cross-attention layer each way, post-LN.

    Q~hand  = LN(Q_hand  + MHA(Q_hand,  Q_joint, Q_joint))
    Q~joint = LN(Q_joint + MHA(Q_joint, Q_hand,  Q_hand))

Per latent frame, the two hand tokens attend to the joint descriptors of *both* slots (2 x 21
keys) and every joint descriptor attends to both hand tokens. The paper writes the equations
with slot-stacked symbols; attending across slots is our reading of that (within one slot a
joint would attend to a single key, which is no attention at all).
Output projections are zero-initialised: at initialisation both residuals are exactly zero.
"""

from __future__ import annotations

import torch
from torch import nn

from vidihand.decoder.config import DecoderConfig


def zero_output_projection(attention: nn.MultiheadAttention) -> nn.MultiheadAttention:
    nn.init.zeros_(attention.out_proj.weight)
    nn.init.zeros_(attention.out_proj.bias)
    return attention


class MutualFusion(nn.Module):
    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        self.hand_from_joints = zero_output_projection(
            nn.MultiheadAttention(cfg.width, cfg.num_heads, batch_first=True)
        )
        self.joints_from_hand = zero_output_projection(
            nn.MultiheadAttention(cfg.width, cfg.num_heads, batch_first=True)
        )
        self.norm_hand = nn.LayerNorm(cfg.width)
        self.norm_joint = nn.LayerNorm(cfg.width)

    def forward(self, q_hand: torch.Tensor, q_joint: torch.Tensor):
        """q_hand [B, F, 2, C], q_joint [B, F, 2, J, C] -> same shapes, fused."""
        b, f, s, j, c = q_joint.shape
        hand = q_hand.reshape(b * f, s, c)
        joint = q_joint.reshape(b * f, s * j, c)
        hand_update = self.hand_from_joints(hand, joint, joint, need_weights=False)[0]
        joint_update = self.joints_from_hand(joint, hand, hand, need_weights=False)[0]
        hand = self.norm_hand(hand + hand_update)
        joint = self.norm_joint(joint + joint_update)
        return hand.reshape(b, f, s, c), joint.reshape(b, f, s, j, c)
