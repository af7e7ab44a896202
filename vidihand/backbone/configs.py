"""Backbone configurations as plain dicts, so a pipeline stage (or a Hydra group) can pass them in unchanged.

Two architectures share one code path:
- ``WAN2_1_VACE_1_3B_TRANSFORMER`` / ``WAN2_1_VAE``: the real Wan2.1-VACE-1.3B layout (diffusers
  conversion-script values, see docs/wan_vace.md §1.1) and the Wan2.1 VAE (class defaults).
- ``TINY_TRANSFORMER`` / ``TINY_VAE``: random-init stand-ins for CPU tests and the embedded demo. They keep the
  REAL block count (30) and VACE-layer pattern (0, 2, ..., 28) so tap names, early-exit depths and block-count
  arithmetic are those of the real model; only the widths shrink (hidden 32 instead of 1536).

Things that must not change between the two, because the control and latent layouts depend on them:
VAE ``z_dim = 16`` with temporal x4 / spatial x8 compression, transformer ``in_channels = 16``,
``vace_in_channels = 96`` (16 inactive + 16 reactive latents + 64 mask channels), ``patch_size = (1, 2, 2)``.
"""

from __future__ import annotations

import copy

# Real Wan2.1-VACE-1.3B transformer (diffusers `WanVACETransformer3DModel` kwargs).
WAN2_1_VACE_1_3B_TRANSFORMER: dict = {
    "patch_size": [1, 2, 2],
    "num_attention_heads": 12,
    "attention_head_dim": 128,  # hidden size 12 x 128 = 1536
    "in_channels": 16,
    "out_channels": 16,
    "text_dim": 4096,  # umT5-XXL d_model
    "freq_dim": 256,
    "ffn_dim": 8960,
    "num_layers": 30,
    "cross_attn_norm": True,
    "qk_norm": "rms_norm_across_heads",
    "eps": 1e-6,
    "image_dim": None,
    "added_kv_proj_dim": None,
    "rope_max_seq_len": 1024,
    "pos_embed_seq_len": None,
    "vace_layers": list(range(0, 30, 2)),
    "vace_in_channels": 96,
}

# Real Wan2.1 VAE (diffusers `AutoencoderKLWan` defaults, written out so the GPU check does not depend on them).
WAN2_1_VAE: dict = {
    "base_dim": 96,
    "z_dim": 16,
    "dim_mult": [1, 2, 4, 4],
    "num_res_blocks": 2,
    "attn_scales": [],
    "temperal_downsample": [False, True, True],
    "dropout": 0.0,
    "latents_mean": [
        -0.7571,
        -0.7089,
        -0.9113,
        0.1075,
        -0.1745,
        0.9653,
        -0.1517,
        1.5508,
        0.4134,
        -0.0715,
        0.5517,
        -0.3632,
        -0.1922,
        -0.9497,
        0.2503,
        -0.2921,
    ],
    "latents_std": [
        2.8184,
        1.4541,
        2.3275,
        2.6558,
        1.2196,
        1.7708,
        2.6052,
        2.0743,
        3.2687,
        2.1526,
        2.8652,
        1.5579,
        1.6382,
        1.1253,
        2.8251,
        1.916,
    ],
}

# Tiny transformer: 30 blocks, VACE at 0, 2, ..., 28, hidden 32 = 2 heads x 16. head_dim 16 is the smallest
# that leaves every RoPE axis a non-empty even share (t/h/w = 8/4/4 channels).
TINY_TRANSFORMER: dict = {
    **WAN2_1_VACE_1_3B_TRANSFORMER,
    "num_attention_heads": 2,
    "attention_head_dim": 16,
    "text_dim": 32,
    "ffn_dim": 64,
}

# Tiny VAE: same compression (x4 time, x8 space) and z_dim 16, 4 base channels.
TINY_VAE: dict = {
    **WAN2_1_VAE,
    "base_dim": 4,
    "dim_mult": [1, 1, 1, 1],
    "num_res_blocks": 1,
}

# Prompt-embedding layout: umT5 output zero-padded to 512 rows (docs/wan_vace.md §4.3).
TEXT_SEQ_LEN = 512

# Sampler defaults (DESIGN §3): UniPC flow prediction, 50 steps, shift 5, no guidance.
SAMPLER_DEFAULTS: dict = {
    "num_steps": 50,
    "shift": 5.0,
    "guidance_scale": 1.0,  # <= 1 means off: one transformer call per step
    "base_seed": 0,
    "conditioning_scale": 1.0,
}

# What a stage passes to `vidihand.backbone.build_backbone`.
TINY_BACKBONE: dict = {
    "source": "tiny",
    "seed": 0,
    "transformer": TINY_TRANSFORMER,
    "vae": TINY_VAE,
    # The tiny model has no text encoder: its "prompt embedding" is a seeded random tensor (see text.py).
    "text": {"seed": 0, "num_tokens": 8},
    "precision": "fp32",
    "vace_checkpoint": None,
}

WAN2_1_VACE_1_3B_BACKBONE: dict = {
    "source": "folder",
    "path": None,  # a local diffusers-format folder of Wan2.1-VACE-1.3B (model_index.json, transformer/, vae/, ...)
    "prompt": "",  # encoded once with the folder's umT5; fine-tuning and extraction must use the same embedding
    "precision": "bf16",
    "vace_checkpoint": None,  # safetensors with only vace_blocks.* / vace_patch_embedding.* tensors
}


def config_copy(config: dict) -> dict:
    """A deep copy, so callers can edit a config without touching the module-level defaults."""
    return copy.deepcopy(config)
