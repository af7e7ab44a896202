"""Every path option of the config made absolute in the driver, before any stage or worker sees it.

Hydra never changes the working directory, so `paths.root=runs/x` means `./runs/x` of the shell
that typed it. A Ray worker runs elsewhere: in its own session folder, and on another node of a
cluster, so a relative path sent to it names another folder (an empty run tree, a dataset root
that is not there). The driver therefore resolves each option that names an artifact or an input
against its own working directory once, here; provenance never holds these paths, so an absolute
path changes no artifact's identity.
"""

from __future__ import annotations

import copy
import os
from typing import Any

MISSING = "???"  # Hydra's mark of a mandatory value nobody set: left for pipeline/settings.py to name

# Options that name one file or folder.
PATH_OPTIONS = (
    "paths.root",
    "hand_model.path",
    "backbone.path",
    "backbone.vace_checkpoint",
    "extract.vace_checkpoint",
    "infer.model",
    "infer.output",
    "evaluate.ground_truth",
    "evaluate.predictions",
    "evaluate.cameras",
    "evaluate.camera_poses",
    "evaluate.output",
    "report.output",
    "storage.scratch_dir",
)
# Not here: `data.cache_dir`. A relative one names a folder under each node's own scratch, resolved
# on the worker (cache_schema/node_cache.py `node_cache_folder`), never the driver's folder.
# Options that name a list of files or folders.
PATH_LIST_OPTIONS = ("infer.inputs", "report.roots")
# The same, inside one dataset (`dataset`, or each `dataset.parts.NAME` of a composed one).
DATASET_PATH_OPTIONS = ("root", "kwargs.root", "kwargs.hand_model_path")
DATASET_PATH_LIST_OPTIONS = ("kwargs.inputs",)


def absolute(value: Any) -> Any:
    """A path string made absolute against the working directory (`~` expanded); anything else
    (null, `???`, a URL, a non-string) as it is."""
    if not isinstance(value, str) or not value.strip() or value == MISSING or "://" in value:
        return value
    return os.path.abspath(os.path.expanduser(value))


def _node(cfg: dict, dotted: str) -> tuple[dict | None, str]:
    """The dict holding the last key of `dotted`, and that key (None when a level is absent)."""
    *parents, last = dotted.split(".")
    node: Any = cfg
    for part in parents:
        node = node.get(part) if isinstance(node, dict) else None
    return (node if isinstance(node, dict) and last in node else None), last


def _resolve(cfg: dict, dotted: str, many: bool) -> None:
    node, key = _node(cfg, dotted)
    if node is None:
        return
    value = node[key]
    node[key] = [absolute(v) for v in value] if many and isinstance(value, list) else absolute(value)


def _is_file_option(value: Any) -> bool:
    """A fine-tune `init_from` that names a file rather than a phase (stages/finetune.py's rule)."""
    return isinstance(value, str) and ("/" in value or value.endswith(".safetensors"))


def absolute_paths(cfg: dict) -> dict:
    """A copy of the plain config with every path option absolute (see the module docstring)."""
    cfg = copy.deepcopy(cfg)
    for dotted in PATH_OPTIONS:
        _resolve(cfg, dotted, many=False)
    for dotted in PATH_LIST_OPTIONS:
        _resolve(cfg, dotted, many=True)
    dataset = cfg.get("dataset")
    if isinstance(dataset, dict):
        parts = [p for p in (dataset.get("parts") or {}).values() if isinstance(p, dict)]
        for part in [dataset, *parts]:
            for dotted in DATASET_PATH_OPTIONS:
                _resolve(part, dotted, many=False)
            for dotted in DATASET_PATH_LIST_OPTIONS:
                _resolve(part, dotted, many=True)
    compare = (cfg.get("evaluate") or {}).get("compare")
    if isinstance(compare, dict):
        for name in compare:
            compare[name] = absolute(compare[name])
    phases = (cfg.get("finetune") or {}).get("phases")
    for phase in (phases or {}).values() if isinstance(phases, dict) else ():
        if isinstance(phase, dict) and _is_file_option(phase.get("init_from")):
            phase["init_from"] = absolute(phase["init_from"])
    return cfg


def log_root(root: str) -> str:
    """Where Hydra writes a run's logs (`hydra.run.dir`): under `paths.root` for a local root; for
    an object-store root, a local folder named after it (`./logs-of/<scheme>/<bucket>/<prefix>`),
    since Hydra writes with plain file calls and a URL would become a folder named "s3:"."""
    text = str(root)
    if "://" not in text or text.startswith("file://"):
        return text
    scheme, rest = text.split("://", 1)
    return os.path.join("logs-of", scheme, rest.strip("/"))


def register_resolvers() -> None:
    """`${log_root:...}` for conf/config.yaml; call before Hydra composes the config."""
    from omegaconf import OmegaConf

    OmegaConf.register_new_resolver("log_root", log_root, replace=True)
