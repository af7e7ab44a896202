"""Checks on a local diffusers-format Wan2.1-VACE folder, so a bad path fails with a list of what is missing.

Expected layout (what ``WanVACEPipeline.save_pretrained`` writes; only safetensors weights are accepted):

    model_index.json
    transformer/  config.json + diffusion_pytorch_model.safetensors (or .safetensors.index.json + its shards)
    vae/          config.json + diffusion_pytorch_model.safetensors (or sharded)
    text_encoder/ config.json + model.safetensors (or .safetensors.index.json + its shards)
    tokenizer/    tokenizer_config.json + tokenizer.json or spiece.model
"""

from __future__ import annotations

import json
from pathlib import Path

from cache_schema.storage import Location, location, on_object_store, stage_tree

_WEIGHTS = {
    "transformer": "diffusion_pytorch_model.safetensors",
    "vae": "diffusion_pytorch_model.safetensors",
    "text_encoder": "model.safetensors",
}
_EXPECTED_CLASSES = {"transformer": "WanVACETransformer3DModel", "vae": "AutoencoderKLWan"}


def _missing_weights(component_dir: Location, weights_name: str) -> list[str]:
    """What is missing for one component's weights: the single file, or the index and any shard it names."""
    if (component_dir / weights_name).is_file():
        return []
    index = component_dir / f"{weights_name}.index.json"
    if not index.is_file():
        return [f"{component_dir.name}/{weights_name} (or {weights_name}.index.json with its shards)"]
    try:
        shards = sorted(set(json.loads(index.read_text())["weight_map"].values()))
    except (json.JSONDecodeError, KeyError) as error:
        return [f"{component_dir.name}/{index.name} is not a valid weights index ({error})"]
    return [f"{component_dir.name}/{shard}" for shard in shards if not (component_dir / shard).is_file()]


def missing_folder_parts(folder: str | Path, components: tuple[str, ...]) -> list[str]:
    """Paths (relative to ``folder``) that ``components`` need and that are absent; empty when complete.
    ``folder`` may be an object-store URL: the same checks, as HEAD and list requests."""
    folder = location(folder)
    if not folder.is_dir():
        return [f"{folder} (the folder itself)"]
    missing = [] if (folder / "model_index.json").is_file() else ["model_index.json"]
    for component in components:
        directory = folder / component
        if not directory.is_dir():
            missing.append(f"{component}/ (the whole folder)")
            continue
        if component == "tokenizer":
            if not (directory / "tokenizer_config.json").is_file():
                missing.append("tokenizer/tokenizer_config.json")
            if not ((directory / "tokenizer.json").is_file() or (directory / "spiece.model").is_file()):
                missing.append("tokenizer/tokenizer.json (or spiece.model)")
            continue
        if not (directory / "config.json").is_file():
            missing.append(f"{component}/config.json")
        missing += _missing_weights(directory, _WEIGHTS[component])
    return missing


def check_folder(folder: str | Path, components: tuple[str, ...] = ("transformer", "vae")) -> Location:
    """The folder, where it lives (a local path or an object-store location), once its layout
    holds: raise ``FileNotFoundError`` listing every missing part, or ``ValueError`` for a non-VACE
    folder. Nothing is downloaded: on a store it is a few HEAD, list and small GET requests."""
    folder = location(folder)
    if isinstance(folder, Path):
        folder = folder.expanduser()
    missing = missing_folder_parts(folder, components)
    if missing:
        listing = "\n".join(f"  - {item}" for item in missing)
        raise FileNotFoundError(
            f"the Wan2.1-VACE folder {folder} is incomplete; missing:\n{listing}\n"
            "Point backbone.path at a complete diffusers-format copy, a local folder or a bucket prefix "
            "(nothing is downloaded from a hub)."
        )
    index = json.loads((folder / "model_index.json").read_text())
    for component in components:
        expected = _EXPECTED_CLASSES.get(component)
        entry = index.get(component)
        if expected and isinstance(entry, list) and len(entry) == 2 and entry[1] != expected:
            raise ValueError(
                f"{folder}/model_index.json names {entry[1]} for {component}, expected {expected}: "
                "this is not a Wan2.1-VACE folder"
            )
    return folder


def check_local_folder(
    folder: str | Path, components: tuple[str, ...] = ("transformer", "vae"), weights_sha256: dict | None = None
) -> Path:
    """The folder as a local path the loaders can open, once `check_folder` passes. On an object
    store: this node's copy (`storage.stage_tree`: staged once per node into scratch, reused while
    the objects keep their ETags, an object replaced since fetched again). `weights_sha256`
    ({"transformer/x.safetensors": hex}, what the driver recorded in the run's identity): the staged
    copy must hash to it, so an object replaced after the driver read it is refused, by name."""
    found = check_folder(folder, components)
    return stage_tree(found, expected_sha256=weights_sha256) if on_object_store(found) else found
