"""What determines a model's weights, as provenance: content hashes, never paths.

`backbone_identity` is the backbone's identity that the `finetune` and `extract` stages record,
`vae_identity` the VAE's that `encode` records, `hand_model_hash` the MANO pair's that every stage
computing with hands records; `cached_file_hash` hashes a large weights file once per (path,
size, mtime). Each is computed once per run through the run's context (pipeline/context.py).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from cache_schema import artifact as art
from cache_schema.storage import is_object_url, location, object_sha256
from pipeline.stage import PipelineError
from vidihand.conventions import MANO_FILE_NAMES


def cached_file_hash(path: Path) -> str:
    """SHA-256 of a large weights file, remembered by (path, size, mtime) across runs."""
    cache = Path(os.environ.get("VIDIHAND_CACHE", Path.home() / ".cache" / "vidihand")) / "file_hashes.json"
    stat = path.stat()
    key = f"{path.resolve()}:{stat.st_size}:{stat.st_mtime_ns}"
    known = json.loads(cache.read_text()) if cache.exists() else {}
    if key not in known:
        known[key] = art.file_sha256(path)
        art.atomic_write_text(cache, json.dumps(known))
    return known[key]


def cached_input_hash(loc) -> str:
    """`cached_file_hash` for a file or an object: an object's SHA-256 is computed by ranged reads
    (no copy; `storage.object_sha256`) once per (URL, size, ETag) and remembered in the same cache."""
    loc = location(loc)
    if isinstance(loc, Path):
        return cached_file_hash(loc)
    cache = Path(os.environ.get("VIDIHAND_CACHE", Path.home() / ".cache" / "vidihand")) / "file_hashes.json"
    stamp = loc.stat()
    key = f"{loc}:{stamp.size}:{stamp.version}"
    known = json.loads(cache.read_text()) if cache.exists() else {}
    if key not in known:
        known[key] = object_sha256(loc)
        art.atomic_write_text(cache, json.dumps(known))
    return known[key]


def with_recorded_weights(bb: dict, identity: dict) -> dict:
    """`bb` as the workers get it: for a backbone folder on an object store, with the weight
    files' SHA-256 the driver put in the run's identity (`weights_sha256`), so that each node's
    staged copy is checked against them. The ETags decide what a node fetches again; this makes an
    object replaced after the driver read it an error naming it, never a run under the old identity."""
    if bb.get("source") != "folder" or not is_object_url(str(bb.get("path") or "")):
        return bb
    # backbone_identity names files "transformer/x.safetensors"; vae_identity names the VAE's by file
    weights = identity.get("weights") or {f"vae/{k}": v for k, v in (identity.get("vae_weights") or {}).items()}
    return {**bb, "weights_sha256": dict(weights)} if weights else bb


def backbone_identity(bb: dict) -> dict:
    """What determines the backbone's weights, without loading a real model: for `tiny`, the
    seeded configs and the hash of the weights they build; for a folder, the content hashes
    of its weight files (cached by size and mtime, or by size and ETag on an object store, where
    they are read from the objects: the driver needs no copy). Never the folder's path."""
    from vidihand.backbone import build_backbone, check_folder

    if bb.get("source") == "tiny":
        backbone = build_backbone(bb | {"vace_checkpoint": None})
        ident = {k: v for k, v in backbone.identity().items() if k != "vace_checkpoint_hash"}
    else:
        if not bb.get("path"):
            raise PipelineError(
                "backbone.path is not set: point it at a diffusers-format Wan2.1-VACE folder (a path or bucket prefix)"
            )
        try:
            folder = check_folder(bb["path"])
        except FileNotFoundError as exc:
            raise PipelineError(str(exc)) from None
        weights = sorted(p for sub in ("transformer", "vae") for p in (folder / sub).glob("*.safetensors"))
        ident = {
            "source": "folder",
            "precision": bb.get("precision"),
            "prompt": bb.get("prompt", ""),
            "weights": {f"{p.parent.name}/{p.name}": cached_input_hash(p) for p in weights},
            "configs": {sub: json.loads((folder / sub / "config.json").read_text()) for sub in ("transformer", "vae")},
        }
    ckpt = location(bb["vace_checkpoint"]) if bb.get("vace_checkpoint") else None  # a file, or an object on a store
    if ckpt and not ckpt.exists():
        raise PipelineError(f"VACE checkpoint {ckpt} does not exist; run stage=finetune or fix extract.vace_checkpoint")
    ident["vace_checkpoint_sha256"] = art.file_sha256(ckpt) if ckpt else None
    return ident


def vae_identity(bb: dict) -> dict:
    """What determines the latents' bytes: the VAE (weights + config), never a path. The prompt is
    recorded too, since its embedding is stored beside the latents."""
    if bb.get("source") == "tiny":
        from vidihand.backbone import TINY_TRANSFORMER, tensors_hash
        from vidihand.backbone.vae import load_vae

        vae = load_vae(bb)
        return {
            "source": "tiny",
            "seed": int(bb.get("seed", 0)),
            "vae_config": {k: v for k, v in dict(vae.config).items() if not k.startswith("_")},  # `_` keys: set order
            "vae_weights": tensors_hash(vae.state_dict()),
            "text": bb.get("text"),
            "text_dim": int((bb.get("transformer") or TINY_TRANSFORMER)["text_dim"]),
        }
    from vidihand.backbone import check_folder

    if not bb.get("path"):
        raise PipelineError(
            "backbone.path is not set: point it at a diffusers-format Wan2.1-VACE folder (a path or bucket prefix)"
        )
    try:
        folder = check_folder(bb["path"], components=("vae",))
    except FileNotFoundError as exc:
        raise PipelineError(str(exc)) from None
    weights = sorted((folder / "vae").glob("*.safetensors"))
    return {
        "source": "folder",
        "prompt": bb.get("prompt", ""),
        "vae_weights": {p.name: cached_input_hash(p) for p in weights},
        "vae_config": (folder / "vae" / "config.json").read_text(),
    }


def hand_model_hash(folder: Path) -> str:
    """Content hash of the MANO pair: part of the provenance of everything computed with it."""
    h = hashlib.sha256()
    for name in MANO_FILE_NAMES:
        h.update((Path(folder) / name).read_bytes())
    return h.hexdigest()
