"""The training component both loops share (decoder: vidihand/decoder/training.py; VACE fine-tune:
vidihand/finetune/loop.py): checkpoints, settings, LR schedule and cadence, callbacks."""

from vidihand.training.callbacks import (
    AfterCheckpoint,
    Barrier,
    StepLog,
    WrapModel,
    keep_model,
    no_after_checkpoint,
    no_barrier,
    no_log,
)
from vidihand.training.checkpoint import (
    checkpoint_step,
    latest_checkpoint,
    read_optimizer_payload,
    read_state,
    resume_point,
    write_checkpoint,
)
from vidihand.training.schedule import Cadence, cosine_with_warmup, lr_scheduler
from vidihand.training.settings import LoopSettings

__all__ = [
    "AfterCheckpoint",
    "Barrier",
    "Cadence",
    "LoopSettings",
    "StepLog",
    "WrapModel",
    "checkpoint_step",
    "cosine_with_warmup",
    "keep_model",
    "latest_checkpoint",
    "lr_scheduler",
    "no_after_checkpoint",
    "no_barrier",
    "no_log",
    "read_optimizer_payload",
    "read_state",
    "resume_point",
    "write_checkpoint",
]
