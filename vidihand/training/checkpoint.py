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
import os
import shutil
from collections.abc import Mapping
from pathlib import Path

import torch
from safetensors.torch import load, load_file, save_file

from cache_schema.checkpoints import CHECKPOINTS, LATEST, OPTIM_FILE, STATE_FILE, step_folder_name
from cache_schema.storage import location, on_object_store, scratch_root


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
    if on_object_store(out_dir):
        return _write_checkpoint_to_store(location(out_dir), step, weights_file, weights, optimizer_payload, state)
    root = Path(out_dir) / CHECKPOINTS
    name = step_folder_name(step)
    tmp = root / f".{name}.tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file({k: v.detach().cpu().contiguous() for k, v in weights.items()}, str(tmp / weights_file))
    torch.save(optimizer_payload, tmp / OPTIM_FILE)
    (tmp / STATE_FILE).write_text(json.dumps(state, indent=1))
    for path in (tmp / weights_file, tmp / OPTIM_FILE, tmp / STATE_FILE, tmp):
        _fsync(path)
    final = root / name
    aside = root / f".{name}{_ASIDE}{os.getpid()}"
    if final.exists():  # the same step again (a resumed run): the old copy stays until the new one is in
        shutil.rmtree(aside, ignore_errors=True)
        os.rename(final, aside)
    os.replace(tmp, final)
    pointer = root / f".{LATEST}.tmp{os.getpid()}"
    pointer.write_text(name)
    _fsync(pointer)
    os.replace(pointer, root / LATEST)
    _fsync(root)
    shutil.rmtree(aside, ignore_errors=True)
    return final


def _write_checkpoint_to_store(out_dir, step, weights_file, weights, optimizer_payload, state):
    """`write_checkpoint` on an object store (no rename): the step folder's files are written on
    node-local scratch by the same calls, uploaded whole one by one with `state.json` last (a folder
    without it is no checkpoint: `latest_checkpoint` requires it), then `latest` is replaced with one
    PUT. A kill leaves `latest` naming the previous step, whose files are untouched. A step written
    again (a resumed run reaching it once more) is rewritten file by file; resume is deterministic,
    so it writes the same bytes."""
    import tempfile

    root = out_dir / CHECKPOINTS
    name = step_folder_name(step)
    with tempfile.TemporaryDirectory(prefix="ckpt-", dir=scratch_root()) as tmp:
        tmp = Path(tmp)
        save_file({k: v.detach().cpu().contiguous() for k, v in weights.items()}, str(tmp / weights_file))
        torch.save(optimizer_payload, tmp / OPTIM_FILE)
        (tmp / STATE_FILE).write_text(json.dumps(state, indent=1))
        for file in (weights_file, OPTIM_FILE, STATE_FILE):
            (root / name / file).upload(tmp / file)
    (root / LATEST).write_text(name)
    return root / name


_ASIDE = ".old"  # `.step_NNNNNNN.old<pid>`: a step folder moved aside while it is rewritten


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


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
    if not isinstance(folder, Path):  # nothing is moved aside on an object store
        return None
    # Killed while rewriting that step: its old copy was moved aside; put it back.
    for aside in sorted(root.glob(f".{name}{_ASIDE}*")):
        if (aside / STATE_FILE).exists() and not folder.exists():
            os.rename(aside, folder)
            return folder
    return None


def read_state(folder: str | Path) -> dict:
    """The `state.json` of one step folder."""
    return json.loads((location(folder) / STATE_FILE).read_text())


def read_safetensors(path) -> dict[str, torch.Tensor]:
    """A safetensors file's tensors: a local file read in place; an object on a store (a checkpoint,
    a phase's `vace.safetensors`, the prompt embedding of an `s3://` root) with one GET, parsed
    from memory, so no copy is left on scratch."""
    path = location(path)
    if isinstance(path, Path):
        return load_file(str(path))
    return load(path.read_bytes())


def read_optimizer_payload(folder: str | Path) -> dict:
    """The `optimizer.pt` of one step folder (tensors and plain containers only: `weights_only=True`)."""
    path = location(folder) / OPTIM_FILE
    if isinstance(path, Path):
        return torch.load(path, weights_only=True)
    import io

    return torch.load(io.BytesIO(path.read_bytes()), weights_only=True)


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
