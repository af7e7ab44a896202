"""The fixed prompt embedding: computed once (the stage stores it beside the cache) and reused for every segment.

Real model: umT5-XXL, as diffusers' ``WanVACEPipeline._get_t5_prompt_embeds`` with ``max_sequence_length=512``
(the ``__call__`` default): tokenise to 512, encode with the attention mask, keep the rows of the real tokens
(incl. ``</s>``) and zero the rest. The zero rows matter: cross-attention has no mask (docs/wan_vace.md §4.3).

Tiny model: no text encoder exists, so the embedding is a seeded standard-normal tensor in the same layout,
``num_tokens`` non-zero rows followed by zero rows up to 512. It only has to be fixed and of the right shape.
"""

from __future__ import annotations

import html
import re
from pathlib import Path

import torch

from .configs import TEXT_SEQ_LEN
from .folder import check_local_folder


def tiny_prompt_embeds(text_dim: int, seed: int = 0, num_tokens: int = 8, seq_len: int = TEXT_SEQ_LEN) -> torch.Tensor:
    """[1, seq_len, text_dim] float32: ``num_tokens`` seeded N(0, 1) rows, zeros after (umT5 padding layout)."""
    if not 0 < num_tokens <= seq_len:
        raise ValueError(f"num_tokens must be in 1..{seq_len}, got {num_tokens}")
    generator = torch.Generator(device="cpu").manual_seed(int(seed))
    embeds = torch.zeros(1, seq_len, text_dim)
    embeds[:, :num_tokens] = torch.randn(1, num_tokens, text_dim, generator=generator)
    return embeds


def clean_prompt(prompt: str) -> str:
    """diffusers' ``prompt_clean``: ftfy.fix_text, double HTML unescape, collapse whitespace.

    ftfy is optional here: for ASCII text ``fix_text`` has nothing to fix, so without ftfy only ASCII prompts
    are accepted (anything else could silently differ from what the model was fine-tuned with).
    """
    try:
        import ftfy
    except ImportError:
        if not prompt.isascii():
            raise ImportError("a non-ASCII prompt needs the `ftfy` package to be cleaned as diffusers does") from None
    else:
        prompt = ftfy.fix_text(prompt)
    prompt = html.unescape(html.unescape(prompt)).strip()
    return re.sub(r"\s+", " ", prompt).strip()


@torch.no_grad()
def encode_prompt(
    folder: str | Path,
    prompt: str,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    max_sequence_length: int = TEXT_SEQ_LEN,
) -> torch.Tensor:
    """umT5 prompt embedding from a local diffusers folder: [1, max_sequence_length, d_model] float32 on the CPU.

    Loads tokenizer/ and text_encoder/ with ``local_files_only`` (nothing is downloaded) and frees them after.
    """
    from transformers import AutoTokenizer, UMT5EncoderModel

    folder = check_local_folder(folder, components=("tokenizer", "text_encoder"))
    tokenizer = AutoTokenizer.from_pretrained(str(folder / "tokenizer"), local_files_only=True)
    encoder = UMT5EncoderModel.from_pretrained(str(folder / "text_encoder"), local_files_only=True, dtype=dtype)
    encoder = encoder.to(device).eval()
    inputs = tokenizer(
        [clean_prompt(prompt)],
        padding="max_length",
        max_length=max_sequence_length,
        truncation=True,
        add_special_tokens=True,
        return_attention_mask=True,
        return_tensors="pt",
    )
    mask = inputs.attention_mask.to(device)
    hidden = encoder(inputs.input_ids.to(device), mask).last_hidden_state  # [1, L, d_model]
    num_real = int(mask.gt(0).sum())
    embeds = torch.zeros_like(hidden)
    embeds[:, :num_real] = hidden[:, :num_real]  # rows past the real tokens are exact zeros, as in the pipeline
    return embeds.float().cpu()
