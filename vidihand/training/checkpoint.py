"""One checkpoint writer and reader for every training loop (the decoder's and the VACE fine-tune's).

A checkpoint is a step folder under `out_dir/checkpoints/` (names: cache_schema/checkpoints.py):
the weights file (`model.safetensors` for the decoder, `vace.safetensors` for the VACE branch
only), `optimizer.pt` (optimizer, LR schedule and, for the decoder, RNG states; read back with
`weights_only=True`) and `state.json` (step, data position, config hash, ...: each loop owns its
keys). The folder is written under a temporary name, fsynced and renamed, then `checkpoints/latest`
is replaced, so a kill at any moment leaves the previous checkpoint whole; a step written again
(a resumed run) moves its old folder aside first, and `latest_checkpoint` puts it back if the
kill came before the new one was in.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import torch
from safetensors.torch import load, load_file, save_file

from cache_schema.checkpoints import CHECKPOINTS, LATEST, OPTIM_FILE, STATE_FILE, step_folder_name
from cache_schema.storage import locate, location, storage_for


def write_checkpoint(
    out_dir: str | Path,
    step: int,
    weights_file: str,
    weights: Mapping[str, torch.Tensor],
    optimizer_payload: dict,
    state: dict,
) -> Path:
    """Write one step folder atomically (rank 0 only) and point `latest` at it; returns the folder.

    Args:
        out_dir: The artifact folder; checkpoints go under `out_dir/checkpoints/`.
        step: The step just finished; names the folder (`step_NNNNNNN`).
        weights_file: The weights file name (`MODEL_FILE` or `VACE_FILE`).
        weights: The tensors to store (detached, moved to the CPU and made contiguous here).
        optimizer_payload: What `optimizer.pt` holds (`torch.save`; plain tensors and containers only).
        state: The body of `state.json`, written as given (key order included).
    """
    store = storage_for(out_dir)
    name = step_folder_name(step)
    # on disk the folder is written under a temporary name, fsynced and renamed in (an old copy of
    # the step moved aside until then); on an object store (no rename) its files are written on
    # node-local scratch by the same calls and uploaded whole, `state.json` last: a folder without
    # it is no checkpoint (`latest_checkpoint` requires it). Resume is deterministic, so a step
    # written again writes the same bytes.
    with store.staged_folder(f"{CHECKPOINTS}/{name}", last=(STATE_FILE,)) as tmp:
        save_file({k: v.detach().cpu().contiguous() for k, v in weights.items()}, str(tmp / weights_file))
        torch.save(optimizer_payload, tmp / OPTIM_FILE)
        (tmp / STATE_FILE).write_text(json.dumps(state, indent=1))
    store.put(f"{CHECKPOINTS}/{LATEST}", name.encode())  # whole or not at all: a kill leaves the previous
    return location(out_dir) / CHECKPOINTS / name


def latest_checkpoint(out_dir: str | Path) -> Path | None:
    """The newest complete step folder of an artifact, or None before its first checkpoint."""
    root = location(out_dir) / CHECKPOINTS
    pointer = root / LATEST
    if not pointer.is_file():
        return None
    name = pointer.read_text().strip()
    folder = root / name
    if (folder / STATE_FILE).is_file():
        return folder
    # Killed while rewriting that step: its old copy was moved aside (on disk); put it back.
    if storage_for(out_dir).restore_folder(f"{CHECKPOINTS}/{name}", marker=STATE_FILE):
        return folder
    return None


def read_state(folder: str | Path) -> dict:
    """The `state.json` of one step folder."""
    return json.loads((location(folder) / STATE_FILE).read_text())


def read_safetensors(path) -> dict[str, torch.Tensor]:
    """A safetensors file's tensors: a local file read in place; an object on a store (a checkpoint,
    a phase's `vace.safetensors`, the prompt embedding of an `s3://` root) with one GET, parsed
    from memory, so no copy is left on scratch."""
    store, key = locate(path)
    return store.read_with(key, load_file, load)


def read_optimizer_payload(folder: str | Path) -> dict:
    """The `optimizer.pt` of one step folder (tensors and plain containers only: `weights_only=True`)."""
    store, key = locate(location(folder) / OPTIM_FILE)
    return store.read_with(key, lambda source: torch.load(source, weights_only=True))


def checkpoint_step(out_dir: str | Path) -> int:
    """The step of the newest checkpoint, 0 when there is none."""
    latest = latest_checkpoint(out_dir)
    return int(read_state(latest)["step"]) if latest is not None else 0


def resume_point(out_dir: str | Path, config_hash: str, kind: str, remedy: str) -> tuple[Path, dict] | None:
    """The newest checkpoint and its state to resume from, or None to start at step 0.

    Args:
        out_dir: The artifact folder.
        config_hash: The hash of the configuration this run trains with.
        kind: What the configuration is, for the error message ("training", "fine-tune").
        remedy: What to do instead, for the error message ("use another output folder").

    Raises:
        ValueError: The checkpoint was written for another configuration.
    """
    folder = latest_checkpoint(out_dir)
    if folder is None:
        return None
    state = read_state(folder)
    if state["config_hash"] != config_hash:
        raise ValueError(
            f"{folder}: checkpoint of another {kind} config ({state['config_hash'][:12]} vs "
            f"{config_hash[:12]}); {remedy} or force=true"
        )
    return folder, state
