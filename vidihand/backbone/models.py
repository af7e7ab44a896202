"""Building the transformer and VAE (tiny random or a local folder), fine-tuned VACE weights, and weight hashes."""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from pathlib import Path

import torch
from diffusers import AutoencoderKLWan, WanVACETransformer3DModel
from safetensors.torch import save_file

from .folder import check_local_folder

VACE_BRANCH_PREFIXES = ("vace_blocks.", "vace_patch_embedding.")


def build_tiny_models(transformer_config: Mapping, vae_config: Mapping, seed: int = 0):
    """Random-init (seeded) transformer and VAE from config dicts, in eval mode, float32 on the CPU.

    Each model gets its own seed offset so changing one config leaves the other's weights unchanged.
    """
    torch.manual_seed(int(seed))
    transformer = WanVACETransformer3DModel(**dict(transformer_config)).eval()
    torch.manual_seed(int(seed) + 1)
    vae = AutoencoderKLWan(**dict(vae_config)).eval()
    return transformer, vae


def load_folder_models(folder: str | Path, dtype: torch.dtype = torch.float32, weights_sha256: dict | None = None):
    """Transformer and VAE from a local diffusers folder (CPU, eval), never touching the network.

    The transformer is loaded straight into ``dtype`` (bfloat16 keeps ``_keep_in_fp32_modules`` in float32,
    as ``cast_transformer`` does), so a bfloat16 folder is never held in two precisions at once: at real
    size that would be 4.3 GB of bfloat16 plus 8.6 GB of float32. The VAE is always float32.
    """
    folder = check_local_folder(folder, components=("transformer", "vae"), weights_sha256=weights_sha256)
    try:
        import accelerate  # noqa: F401  (diffusers 0.43 refuses to load this model class without it)
    except ImportError:
        raise ImportError("loading WanVACETransformer3DModel from a folder needs the `accelerate` package") from None
    common = {"local_files_only": True, "use_safetensors": True}
    transformer = WanVACETransformer3DModel.from_pretrained(
        str(folder), subfolder="transformer", torch_dtype=dtype, **common
    )
    vae = AutoencoderKLWan.from_pretrained(str(folder), subfolder="vae", torch_dtype=torch.float32, **common)
    return transformer.eval(), vae.eval()


def cast_transformer(transformer: torch.nn.Module, dtype: torch.dtype) -> torch.nn.Module:
    """Cast parameters to ``dtype`` the way ``from_pretrained(torch_dtype=...)`` does.

    Parameters under a module named in ``_keep_in_fp32_modules`` (norms, modulation tables, time embedder)
    stay float32 (diffusers issue #10992). Buffers (the float64 RoPE tables) are left as they are.
    """
    keep = tuple(getattr(transformer, "_keep_in_fp32_modules", None) or ())
    for name, param in transformer.named_parameters():
        target = torch.float32 if any(part in keep for part in name.split(".")) else dtype
        param.data = param.data.to(target)
    return transformer


def is_vace_branch(name: str) -> bool:
    return name.startswith(VACE_BRANCH_PREFIXES)


def vace_branch_parameter_names(transformer: torch.nn.Module) -> list[str]:
    """Sorted names of the VACE-branch tensors (vace_blocks.*, vace_patch_embedding.*): what fine-tuning trains."""
    return sorted(name for name in transformer.state_dict() if is_vace_branch(name))


def vace_branch_state_dict(transformer: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {name: t for name, t in transformer.state_dict().items() if is_vace_branch(name)}


def save_vace_checkpoint(transformer: torch.nn.Module, path: str | Path, metadata: Mapping[str, str] | None = None):
    """Write only the VACE-branch tensors to a safetensors file."""
    tensors = {name: t.detach().cpu().contiguous() for name, t in vace_branch_state_dict(transformer).items()}
    save_file(tensors, str(path), metadata=dict(metadata) if metadata else None)


def _listed(names, limit: int = 8) -> str:
    names = sorted(names)
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names)} in all)" if len(names) > limit else "")


def read_vace_checkpoint(transformer: torch.nn.Module, path) -> dict[str, torch.Tensor]:
    """Load and validate a VACE-branch checkpoint against ``transformer``; raises ``ValueError`` on any mismatch.

    ``path``: a local file, or an object-store location (``s3://…``, a ``cache_schema.storage.ObjectPath``)."""
    from cache_schema.storage import location
    from vidihand.training.checkpoint import read_safetensors

    path = location(path)
    if not path.is_file():
        raise FileNotFoundError(f"VACE checkpoint {path} does not exist")
    tensors = read_safetensors(path)
    expected = vace_branch_state_dict(transformer)
    problems = []
    outside = [name for name in tensors if not is_vace_branch(name)]
    if outside:
        problems.append(f"tensors outside the VACE branch: {_listed(outside)}")
    unexpected = [name for name in tensors if is_vace_branch(name) and name not in expected]
    if unexpected:
        problems.append(f"VACE tensors this model does not have: {_listed(unexpected)}")
    missing = [name for name in expected if name not in tensors]
    if missing:
        problems.append(f"missing VACE tensors: {_listed(missing)}")
    wrong = [
        f"{name} {list(tensors[name].shape)} != {list(t.shape)}"
        for name, t in expected.items()
        if name in tensors and tensors[name].shape != t.shape
    ]
    if wrong:
        problems.append(f"shape mismatches: {_listed(wrong)}")
    if problems:
        raise ValueError(f"VACE checkpoint {path} does not fit this backbone: " + "; ".join(problems))
    return tensors


@torch.no_grad()
def apply_vace_checkpoint(transformer: torch.nn.Module, path: str | Path) -> str:
    """Copy a fine-tuned VACE branch into ``transformer`` (each tensor keeps the model's dtype and device).

    Returns the checkpoint's content hash (``tensors_hash``) for provenance.
    """
    tensors = read_vace_checkpoint(transformer, path)
    state = transformer.state_dict()
    for name, tensor in tensors.items():
        state[name].copy_(tensor.to(device=state[name].device, dtype=state[name].dtype))
    return tensors_hash(tensors)


def tensors_hash(tensors: Mapping[str, torch.Tensor]) -> str:
    """Stable content hash of named tensors: SHA-256 over (name, dtype, shape, raw bytes) in sorted name order.

    Independent of file layout, process and device; changes with any value, dtype or shape.
    """
    digest = hashlib.sha256()
    for name in sorted(tensors):
        tensor = tensors[name].detach().to("cpu").contiguous()
        digest.update(f"{name}|{str(tensor.dtype).removeprefix('torch.')}|{list(tensor.shape)}\n".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy())  # buffer protocol: no extra copy
    return "sha256:" + digest.hexdigest()


def weights_hash(module: torch.nn.Module) -> str:
    """``tensors_hash`` of a module's state dict (parameters and persistent buffers)."""
    return tensors_hash(module.state_dict())
