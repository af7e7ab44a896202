"""Hand-token branch: two slot queries read the token grid through shared decoder layers.

Slot 0 is the left hand, slot 1 the right (docs/conventions.md); identity is fixed by the query row,
so no handedness classifier exists anywhere in the decoder.
"""

from __future__ import annotations

import torch
from torch import nn

from vidihand.decoder.config import DecoderConfig

NUM_SLOTS = 2


class DecoderLayer(nn.Module):
    """Transformer-decoder layer: self-attention, dense cross-attention, GELU FFN.

    Pre-LN residual blocks (the paper does not say pre or post for these layers; pre-LN keeps a
    stack of them trainable without warm-up tricks, and the paper's only explicit post-LN block
    is the fusion layer).
    """

    def __init__(self, width: int, num_heads: int, ffn_dim: int):
        super().__init__()
        self.norm_self = nn.LayerNorm(width)
        self.self_attn = nn.MultiheadAttention(width, num_heads, batch_first=True)
        self.norm_cross = nn.LayerNorm(width)
        self.cross_attn = nn.MultiheadAttention(width, num_heads, batch_first=True)
        self.norm_ffn = nn.LayerNorm(width)
        self.ffn = nn.Sequential(nn.Linear(width, ffn_dim), nn.GELU(), nn.Linear(ffn_dim, width))

    def forward(self, queries: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """queries [N, Q, width], memory [N, M, width] -> [N, Q, width]."""
        q = self.norm_self(queries)
        queries = queries + self.self_attn(q, q, q, need_weights=False)[0]
        q = self.norm_cross(queries)
        queries = queries + self.cross_attn(q, memory, memory, need_weights=False)[0]
        return queries + self.ffn(self.norm_ffn(queries))


def run_decoder_layers(layers: nn.ModuleList, queries: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
    """Apply decoder layers per latent frame.

    Args:
        queries: [B, F, Q, width]
        tokens:  [B, F, N, width] (the memory of frame l is that frame's H*W tokens)

    Returns:
        [B, F, Q, width]
    """
    b, f, nq, c = queries.shape
    q = queries.reshape(b * f, nq, c)
    mem = tokens.reshape(b * f, tokens.shape[2], c)
    for layer in layers:
        q = layer(q, mem)
    return q.reshape(b, f, nq, c)


class HandTokenBranch(nn.Module):
    """tokens [B, F, N, width] -> Q_hand [B, F, 2, width]."""

    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        self.queries = nn.Parameter(initial_slot_queries(cfg.width, cfg.query_offset))
        self.layers = nn.ModuleList(
            [DecoderLayer(cfg.width, cfg.num_heads, cfg.ffn_dim) for _ in range(cfg.hand_layers)]
        )

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        b, f = tokens.shape[:2]
        queries = self.queries.to(tokens.dtype).expand(b, f, -1, -1)
        return run_decoder_layers(self.layers, queries, tokens)


def initial_slot_queries(width: int, offset: float) -> torch.Tensor:
    """Two queries with deliberately different initial offsets: +offset*d and -offset*d along a
    random sign vector d (plus small noise). Identical queries would receive identical
    attention and gradients and the two slots could not separate; opposite offsets make them
    distinct from step 0 without favouring either side. Returns [2, width]."""
    direction = torch.randint(0, 2, (width,)).float() * 2 - 1  # entries +-1
    base = torch.randn(NUM_SLOTS, width) * 0.02
    signs = torch.tensor([1.0, -1.0])[:, None]
    return base + offset * signs * direction[None]
