"""A diffusers-format Wan2.1-VACE-1.3B folder with random weights, laid out as the real one.

    python tests/real_size/folder.py DEST        # writes DEST (about 4.5 GB), reuses a complete one

What a user points ``backbone.path`` at, with every part the real folder has: ``model_index.json``
and ``scheduler/`` from ``WanVACEPipeline.save_pretrained``; ``transformer/`` with the real
Wan2.1-VACE-1.3B config (``WAN2_1_VACE_1_3B_TRANSFORMER``: 30 blocks of hidden size 1536, VACE
at blocks 0, 2, ..., 28) and ``vae/`` with the real Wan2.1 VAE config (``WAN2_1_VAE``), both as
bfloat16 safetensors; ``text_encoder/`` an umT5 encoder (``UMT5EncoderModel``) of the real output
width 4096 but one small layer and a word-level ``tokenizer/`` (the 4.7 B-parameter umT5-XXL
would not fit the CPU check; only its output layout reaches the transformer).

The weights are random (seeded), so the features mean nothing; shapes, dtypes, config names,
file layout and the cost of every step are those of the real model. The transformer is
initialised directly in bfloat16 (no float32 copy of its 2.15 B parameters is ever made).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # run as a script from anywhere

import torch  # noqa: E402

from vidihand.backbone import WAN2_1_VACE_1_3B_TRANSFORMER, WAN2_1_VAE  # noqa: E402

# The stand-in text encoder: umT5's layout (gated-GELU feed-forward, relative position buckets,
# no shared relative bias across layers) at the real model width, everything else small.
TEXT_ENCODER = {
    "d_model": 4096,  # umT5-XXL's output width: the transformer's text_dim
    "d_kv": 64,
    "d_ff": 256,
    "num_layers": 1,
    "num_heads": 2,
    "feed_forward_proj": "gated-gelu",
    "relative_attention_num_buckets": 32,
    "relative_attention_max_distance": 128,
    "dropout_rate": 0.0,
    "layer_norm_epsilon": 1e-6,
}
VOCABULARY = ["<pad>", "</s>", "<unk>", "a", "video", "of", "two", "hands", "hand", "left", "right", "object"]
SEED = 0
COMPLETE = ".complete.json"  # written last: a folder without it is rebuilt


def folder_recipe() -> dict:
    """Everything that decides the folder's bytes; a folder made from another recipe is rebuilt."""
    return {
        "transformer": WAN2_1_VACE_1_3B_TRANSFORMER,
        "vae": WAN2_1_VAE,
        "text_encoder": TEXT_ENCODER,
        "vocabulary": VOCABULARY,
        "seed": SEED,
        "dtype": "bfloat16",
        "torch": torch.__version__.split("+")[0],
    }


def recipe_hash() -> str:
    return hashlib.sha256(json.dumps(folder_recipe(), sort_keys=True).encode()).hexdigest()[:16]


def is_complete(folder: Path) -> bool:
    marker = folder / COMPLETE
    return marker.is_file() and json.loads(marker.read_text()).get("recipe") == recipe_hash()


def _tokenizer():
    """A fast word-level tokenizer that appends ``</s>``, as umT5's does, saved as tokenizer.json."""
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    vocab = {word: index for index, word in enumerate(VOCABULARY)}
    tokenizer = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tokenizer.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", 1)])
    return PreTrainedTokenizerFast(tokenizer_object=tokenizer, pad_token="<pad>", eos_token="</s>", unk_token="<unk>")


def _bfloat16_models():
    """Transformer and VAE initialised directly in bfloat16 (their own init, seeded), eval mode."""
    from diffusers import AutoencoderKLWan, WanVACETransformer3DModel

    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.bfloat16)
    try:
        torch.manual_seed(SEED)
        transformer = WanVACETransformer3DModel(**WAN2_1_VACE_1_3B_TRANSFORMER).eval()
        torch.manual_seed(SEED + 1)
        vae = AutoencoderKLWan(**WAN2_1_VAE).eval()
    finally:
        torch.set_default_dtype(previous)
    return transformer, vae


def write_folder(dest: str | Path) -> Path:
    """Write the folder at ``dest`` (replacing an incomplete or outdated one); returns ``dest``."""
    from diffusers import UniPCMultistepScheduler, WanVACEPipeline
    from transformers import UMT5Config, UMT5EncoderModel

    dest = Path(dest)
    if is_complete(dest):
        return dest
    shutil.rmtree(dest, ignore_errors=True)
    tmp = dest.with_name(f".{dest.name}.partial")
    shutil.rmtree(tmp, ignore_errors=True)
    transformer, vae = _bfloat16_models()
    torch.manual_seed(SEED + 2)
    text_encoder = UMT5EncoderModel(UMT5Config(vocab_size=len(VOCABULARY), **TEXT_ENCODER)).eval()
    # The real folder's scheduler (flow matching, shift 5); extraction builds its own from backbone.sampler.
    scheduler = UniPCMultistepScheduler(prediction_type="flow_prediction", use_flow_sigmas=True, flow_shift=5.0)
    pipeline = WanVACEPipeline(
        tokenizer=_tokenizer(), text_encoder=text_encoder, vae=vae, scheduler=scheduler, transformer=transformer
    )
    pipeline.save_pretrained(str(tmp), safe_serialization=True)
    (tmp / COMPLETE).write_text(json.dumps({"recipe": recipe_hash(), "made_at": time.time()}) + "\n")
    tmp.rename(dest)
    return dest


def folder_bytes(folder: Path) -> int:
    return sum(f.stat().st_size for f in Path(folder).rglob("*") if f.is_file())


def main() -> None:
    parser = argparse.ArgumentParser(description="write a random-weight Wan2.1-VACE-1.3B diffusers folder")
    parser.add_argument("dest")
    args = parser.parse_args()
    start = time.perf_counter()
    folder = write_folder(args.dest)
    print(json.dumps({"folder": str(folder), "bytes": folder_bytes(folder), "seconds": time.perf_counter() - start}))


if __name__ == "__main__":
    main()
