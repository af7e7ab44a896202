"""Wan2.1-VACE backbone: VACE conditioning, deterministic sampling and multi-tap activation capture.

Typical use (the extract stage does this per segment)::

    backbone = build_backbone(TINY_BACKBONE)            # or a folder config with a path
    prompt = prompt_embeddings(TINY_BACKBONE, backbone) # once; stored beside the cache
    feats = backbone.extract_segment(frames, "arctic/s01/000000", prompt, ["L15_s34"])
    feats["L15_s34"].shape                              # [C, F_lat, H_pat, W_pat]
"""

from __future__ import annotations

from collections.abc import Mapping

from .conditioning import VaceContextBuilder, frames_to_video, latent_shape, normalized_latents
from .configs import (
    SAMPLER_DEFAULTS,
    TEXT_SEQ_LEN,
    TINY_BACKBONE,
    TINY_TRANSFORMER,
    TINY_VAE,
    WAN2_1_VACE_1_3B_BACKBONE,
    WAN2_1_VACE_1_3B_TRANSFORMER,
    WAN2_1_VAE,
)
from .extractor import PRECISIONS, Backbone, taps_by_step
from .folder import check_local_folder, missing_folder_parts
from .forward import ForwardResult, blocks_per_call, vace_forward
from .models import (
    VACE_BRANCH_PREFIXES,
    apply_vace_checkpoint,
    cast_transformer,
    read_vace_checkpoint,
    save_vace_checkpoint,
    tensors_hash,
    vace_branch_parameter_names,
    vace_branch_state_dict,
    weights_hash,
)
from .sampling import SamplerSettings, Tap, make_scheduler, parse_taps, schedule_provenance, segment_noise, segment_seed
from .text import encode_prompt, tiny_prompt_embeds


def build_backbone(config: Mapping, device: str = "cpu") -> Backbone:
    """A Backbone from a plain config dict (``TINY_BACKBONE`` or ``WAN2_1_VACE_1_3B_BACKBONE`` with a path)."""
    source = config.get("source")
    precision = config.get("precision", "fp32")
    if source == "tiny":
        backbone = Backbone.tiny(
            int(config.get("seed", 0)),
            device=device,
            precision=precision,
            transformer_config=config.get("transformer"),
            vae_config=config.get("vae"),
        )
    elif source == "folder":
        if not config.get("path"):
            raise ValueError("backbone source 'folder' needs `path`: a local diffusers-format Wan2.1-VACE folder")
        backbone = Backbone.from_folder(config["path"], device=device, precision=precision)
    else:
        raise ValueError(f"backbone source must be 'tiny' or 'folder', got {source!r}")
    if config.get("vace_checkpoint"):
        backbone.apply_vace_checkpoint(config["vace_checkpoint"])
    return backbone


def prompt_embeddings(config: Mapping, backbone: Backbone, device: str = "cpu"):
    """The fixed prompt embedding [1, 512, text_dim] for a backbone config (compute once, store, reuse)."""
    if config.get("source") == "tiny":
        text = dict(config.get("text") or {})
        return tiny_prompt_embeds(
            backbone.text_dim, seed=int(text.get("seed", 0)), num_tokens=int(text.get("num_tokens", 8))
        )
    return encode_prompt(config["path"], config.get("prompt", ""), device=device)


__all__ = [
    "Backbone",
    "ForwardResult",
    "PRECISIONS",
    "SAMPLER_DEFAULTS",
    "SamplerSettings",
    "TEXT_SEQ_LEN",
    "TINY_BACKBONE",
    "TINY_TRANSFORMER",
    "TINY_VAE",
    "Tap",
    "VACE_BRANCH_PREFIXES",
    "VaceContextBuilder",
    "WAN2_1_VACE_1_3B_BACKBONE",
    "WAN2_1_VACE_1_3B_TRANSFORMER",
    "WAN2_1_VAE",
    "apply_vace_checkpoint",
    "blocks_per_call",
    "build_backbone",
    "cast_transformer",
    "check_local_folder",
    "encode_prompt",
    "frames_to_video",
    "latent_shape",
    "make_scheduler",
    "normalized_latents",
    "missing_folder_parts",
    "parse_taps",
    "prompt_embeddings",
    "read_vace_checkpoint",
    "save_vace_checkpoint",
    "schedule_provenance",
    "segment_noise",
    "segment_seed",
    "taps_by_step",
    "tensors_hash",
    "tiny_prompt_embeds",
    "vace_branch_parameter_names",
    "vace_branch_state_dict",
    "vace_forward",
    "weights_hash",
]
