"""What changes when the fine-tune runs under FSDP: gathering the full state onto rank 0 for a
checkpoint, loading an optimizer state back into shards, and clipping the global gradient norm.
Under DDP (or one process) each is the plain single-module operation."""

from __future__ import annotations

import torch

from vidihand.backbone import VACE_BRANCH_PREFIXES, vace_branch_state_dict


def is_fsdp(model) -> bool:
    try:
        from torch.distributed.fsdp import FullyShardedDataParallel
    except ImportError:
        return False
    return isinstance(model, FullyShardedDataParallel)


def gather_state(wrapped, transformer, optimizer, scheduler) -> tuple[dict, dict]:
    """(VACE-branch tensors, optimizer payload) of a checkpoint. Under FSDP every rank must call this:
    the full state is gathered onto rank 0 (the other ranks get empty tensors dicts)."""
    if not is_fsdp(wrapped):
        return vace_branch_state_dict(transformer), {
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
        }
    from torch.distributed.fsdp import FullOptimStateDictConfig, FullStateDictConfig, StateDictType
    from torch.distributed.fsdp import FullyShardedDataParallel as FSDP

    with FSDP.state_dict_type(
        wrapped,
        StateDictType.FULL_STATE_DICT,
        FullStateDictConfig(offload_to_cpu=True, rank0_only=True),
        FullOptimStateDictConfig(offload_to_cpu=True, rank0_only=True),
    ):
        full = wrapped.state_dict()
        optim = FSDP.optim_state_dict(wrapped, optimizer)
    vace = {k: v for k, v in full.items() if k.startswith(VACE_BRANCH_PREFIXES)}
    return vace, {"optimizer": optim, "scheduler": scheduler.state_dict()}


def load_optimizer_state(wrapped, optimizer, payload: dict) -> None:
    """Load a checkpoint's optimizer state (a full one, as `gather_state` saved it)."""
    if is_fsdp(wrapped):
        from torch.distributed.fsdp import FullyShardedDataParallel as FSDP

        optimizer.load_state_dict(FSDP.optim_state_dict_to_load(wrapped, optimizer, payload["optimizer"]))
    else:
        optimizer.load_state_dict(payload["optimizer"])


def clip_gradients(wrapped, params: list[torch.nn.Parameter], max_norm: float) -> None:
    """Clip to `max_norm` (nothing when it is 0): under FSDP the norm over all shards."""
    if max_norm > 0 and is_fsdp(wrapped):
        wrapped.clip_grad_norm_(max_norm)
    elif max_norm > 0:
        torch.nn.utils.clip_grad_norm_(params, max_norm)
