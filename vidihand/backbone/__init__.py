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
    config_copy,
)
from .extractor import PRECISIONS, Backbone, taps_by_step
from .folder import check_folder, check_local_folder, missing_folder_parts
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
from .modes import (
    DINOV3_MISSING,
    EXTRACTION_MODES,
    extract_features,
    extract_noised_latents,
    extraction_mode,
    extraction_provenance,
    randomly_initialised,
)
from .sampling import SamplerSettings, Tap, make_scheduler, parse_taps, schedule_provenance, segment_noise, segment_seed
from .text import encode_prompt, tiny_prompt_embeds


def build_backbone(config: Mapping, device: str = "cpu") -> Backbone:
    """A Backbone from a plain config dict (``TINY_BACKBONE`` or ``WAN2_1_VACE_1_3B_BACKBONE`` with a path)."""
    source = config.get("source")
    precision = config.get("precision", "fp32")
    extraction_mode(config)  # an unknown mode fails here, before any weight is read
    if source == "dinov3":
        raise ValueError(DINOV3_MISSING)
    if config.get("random_init"):  # the backbone-comparison row: same architecture, fresh weights, pretrained VAE
        transformer, vae = _models_of(config)
        transformer = randomly_initialised(transformer, int(config.get("random_seed", 0)))
        origin = {"source": source, "random_init": True, "random_seed": int(config.get("random_seed", 0))}
        backbone = Backbone(transformer, vae, device=device, precision=precision, source=origin)
    elif source == "tiny":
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
        backbone = Backbone.from_folder(
            config["path"], device=device, precision=precision, weights_sha256=config.get("weights_sha256")
        )
    else:
        raise ValueError(f"backbone source must be 'tiny' or 'folder', got {source!r}")
    if config.get("vace_checkpoint"):
        backbone.apply_vace_checkpoint(config["vace_checkpoint"])
    backbone.extraction = extraction_mode(config)  # read by modes.extract_features
    return backbone


def _models_of(config: Mapping):
    """(transformer, VAE) of a tiny or folder config, on the CPU, as built or loaded."""
    if config.get("source") == "tiny":
        from .models import build_tiny_models

        transformer_config = config_copy(dict(config.get("transformer") or TINY_TRANSFORMER))
        vae_config = config_copy(dict(config.get("vae") or TINY_VAE))
        return build_tiny_models(transformer_config, vae_config, seed=int(config.get("seed", 0)))
    if config.get("source") == "folder" and config.get("path"):
        from .models import load_folder_models

        return load_folder_models(config["path"])
    raise ValueError(f"backbone random_init needs source 'tiny' or 'folder' with a path, got {dict(config)!r}")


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
    "DINOV3_MISSING",
    "EXTRACTION_MODES",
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
    "check_folder",
    "check_local_folder",
    "encode_prompt",
    "extract_features",
    "extract_noised_latents",
    "extraction_mode",
    "extraction_provenance",
    "frames_to_video",
    "latent_shape",
    "make_scheduler",
    "normalized_latents",
    "missing_folder_parts",
    "parse_taps",
    "prompt_embeddings",
    "randomly_initialised",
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
