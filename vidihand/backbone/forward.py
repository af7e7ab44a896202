"""One WanVACETransformer3DModel call, written out so it can capture residuals and stop early.

It composes the model's own sub-modules in the order of ``WanVACETransformer3DModel.forward`` (diffusers
0.43), so a full call returns the same velocity as ``transformer(...).sample``:

  1. RoPE table for the latent grid
  2. patch-embed the noisy latents and the VACE context into tokens      [B, N, C]
  3. time and text embeddings
  4. VACE hints: vace_blocks[0..K-1], each feeding the next               K x [B, N, C]
  5. base blocks; after block ``vace_layers[k]`` add ``scale_k * hint_k``
  6. (full call only) output norm, projection, unpatchify -> velocity   [B, 16, F, H, W]

Two departures, both for extraction: the residual after chosen blocks is returned, and with
``stop_after_layer`` the call ends after that block. Then only the hints up to that depth are computed
(hint k depends only on x_t, t, text and the control, never on base-block outputs, so computing fewer does
not change the ones computed).

Token order is frame-major: token = f * H_pat * W_pat + h * W_pat + w.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable

import torch


@dataclasses.dataclass
class ForwardResult:
    velocity: torch.Tensor | None  # [B, 16, F_lat, H_lat, W_lat]; None when the call stopped early
    residuals: dict[int, torch.Tensor]  # layer -> [B, C, F_pat, H_pat, W_pat], residual after block (+ hint)


def patch_grid(transformer, latent_shape: tuple[int, ...]) -> tuple[int, int, int]:
    """(F_pat, H_pat, W_pat) of a latent tensor shape [B, C, F, H, W]."""
    p_t, p_h, p_w = transformer.config.patch_size
    _, _, frames, height, width = latent_shape
    return frames // p_t, height // p_h, width // p_w


def to_tokens(grid: torch.Tensor) -> torch.Tensor:
    """[B, C, F, H, W] -> [B, F*H*W, C] (frame-major)."""
    return grid.flatten(2).transpose(1, 2)


def to_grid(tokens: torch.Tensor, grid: tuple[int, int, int]) -> torch.Tensor:
    """[B, F*H*W, C] -> [B, C, F, H, W], inverse of ``to_tokens``."""
    batch, _, channels = tokens.shape
    return tokens.transpose(1, 2).reshape(batch, channels, *grid)


def vace_hint_layers(transformer) -> list[int]:
    """Base-block index after which hint k is added (diffusers pops hints in order as it meets vace layers)."""
    layers = [int(x) for x in transformer.config.vace_layers]
    if layers != sorted(set(layers)):
        raise ValueError(f"vace_layers must be strictly increasing, got {layers}")
    return layers


def num_hints_needed(hint_layers: list[int], last_layer: int) -> int:
    """How many hints the base blocks 0..last_layer consume."""
    return sum(1 for layer in hint_layers if layer <= last_layer)


def unpatchify(transformer, tokens: torch.Tensor, grid: tuple[int, int, int]) -> torch.Tensor:
    """[B, N, C_out * p_t * p_h * p_w] -> [B, C_out, F, H, W], the model's own channel/patch order."""
    p_t, p_h, p_w = transformer.config.patch_size
    batch = tokens.shape[0]
    x = tokens.reshape(batch, *grid, p_t, p_h, p_w, -1)  # [B, F, H, W, pt, ph, pw, C]
    x = x.permute(0, 7, 1, 4, 2, 5, 3, 6)  # [B, C, F, pt, H, ph, W, pw]
    return x.flatten(6, 7).flatten(4, 5).flatten(2, 3)


def output_head(transformer, tokens: torch.Tensor, temb: torch.Tensor, grid) -> torch.Tensor:
    """Modulated output norm + projection + unpatchify: residual tokens [B, N, C] -> velocity [B, 16, F, H, W]."""
    shift, scale = (transformer.scale_shift_table.to(temb.device) + temb.unsqueeze(1)).chunk(2, dim=1)
    x = (transformer.norm_out(tokens.float()) * (1 + scale) + shift).type_as(tokens)
    return unpatchify(transformer, transformer.proj_out(x), grid)


def vace_forward(
    transformer,
    latents: torch.Tensor,
    timestep: torch.Tensor,
    text_embeds: torch.Tensor,
    context: torch.Tensor,
    *,
    conditioning_scale: torch.Tensor | None = None,
    capture_layers: Iterable[int] = (),
    stop_after_layer: int | None = None,
) -> ForwardResult:
    """One transformer call with residual capture and optional early exit.

    latents:            [B, 16, F, H, W] noisy latents x_t
    timestep:           [B] (int64, as the pipeline passes ``t.expand(B)``)
    text_embeds:        [B, S, text_dim] (S = 512 for umT5)
    context:            [B, 96, F, H, W] VACE context, same latent grid as ``latents``
    conditioning_scale: [len(vace_layers)] per-hint scale; ones when None (the pipeline default)
    capture_layers:     base-block indices whose residual (after the block and its hint) is returned
    stop_after_layer:   end the call after this block (no output head); None runs the full model
    """
    capture = sorted({int(layer) for layer in capture_layers})
    num_layers = len(transformer.blocks)
    if any(not 0 <= layer < num_layers for layer in capture):
        raise ValueError(f"capture layers {capture} outside 0..{num_layers - 1}")
    if stop_after_layer is not None and capture and max(capture) > stop_after_layer:
        raise ValueError(f"capture layer {max(capture)} is deeper than stop_after_layer={stop_after_layer}")
    if latents.shape[2:] != context.shape[2:]:
        # diffusers silently zero-pads a shorter control; for extraction a mismatch is always a bug.
        raise ValueError(
            f"VACE context grid {tuple(context.shape[2:])} differs from the latent grid {tuple(latents.shape[2:])}"
        )
    hint_layers = vace_hint_layers(transformer)
    last_layer = num_layers - 1 if stop_after_layer is None else int(stop_after_layer)
    n_hints = num_hints_needed(hint_layers, last_layer)
    if conditioning_scale is None:
        conditioning_scale = context.new_ones(len(hint_layers))
    if conditioning_scale.numel() != len(hint_layers):
        raise ValueError(f"conditioning_scale has {conditioning_scale.numel()} values, need {len(hint_layers)}")
    scales = torch.unbind(conditioning_scale)
    grid = patch_grid(transformer, latents.shape)

    # 1. RoPE (self-attention only), cos/sin each [1, N, 1, head_dim]
    rotary_emb = transformer.rope(latents)

    # 2. Tokens: x [B, N, C] from the latents, c [B, N, C] from the VACE context
    x = to_tokens(transformer.patch_embedding(latents))
    c = to_tokens(transformer.vace_patch_embedding(context))

    # 3. temb [B, C] (for the head), timestep_proj [B, 6, C] (block modulation), text [B, S, C]
    temb, timestep_proj, text, _ = transformer.condition_embedder(timestep, text_embeds, None)
    timestep_proj = timestep_proj.unflatten(1, (6, -1))

    # 4. VACE hints. Every VACE block gets the pre-block-0 tokens x; only block 0 uses them (proj_in(c) + x).
    hints = []
    for block in transformer.vace_blocks[:n_hints]:
        hint, c = block(x, text, c, timestep_proj, rotary_emb)
        hints.append(hint)

    # 5. Base blocks, the hint of a VACE layer added right after its block (before the next block reads it).
    residuals: dict[int, torch.Tensor] = {}
    next_hint = 0
    for index in range(last_layer + 1):
        x = transformer.blocks[index](x, text, timestep_proj, rotary_emb)
        if next_hint < len(hint_layers) and index == hint_layers[next_hint]:
            x = x + hints[next_hint].to(x.device) * scales[next_hint]
            next_hint += 1
        if index in capture:
            residuals[index] = to_grid(x, grid).clone()

    # 6. Output head, only when the whole model ran.
    velocity = None if stop_after_layer is not None else output_head(transformer, x, temb, grid)
    return ForwardResult(velocity=velocity, residuals=residuals)


def blocks_per_call(transformer, stop_after_layer: int | None = None) -> int:
    """Transformer blocks (base + VACE) one call runs: the unit of the benchmark's theoretical ratios."""
    num_layers = len(transformer.blocks)
    last = num_layers - 1 if stop_after_layer is None else stop_after_layer
    return (last + 1) + num_hints_needed(vace_hint_layers(transformer), last)
