"""Hand-overlay fine-tuning of the VACE branch (paper §3.2, Stage 1a / 1b), free of Ray and Hydra.

Modules: `settings` (PhaseSettings: one curriculum phase), `objective` (rectified-flow matching:
training sigmas, loss weights, the loss, the probe loss), `data` (LatentBatches from the latent
cache), `distributed` (FSDP state gathering and loading), `loop` (train_vace_phase, the trainable
set). The VAE encoding the encode stage
runs (`load_vae`, `LatentEncoder`) lives in vidihand.backbone.vae.
"""

from vidihand.finetune.data import LatentBatches
from vidihand.finetune.loop import parameter_counts, train_vace_phase, trainable_vace_parameters
from vidihand.finetune.objective import (
    PROBE_SIGMAS,
    flow_matching_loss,
    loss_weights,
    probe_loss,
    sample_sigmas,
    step_generator,
    training_sigmas,
)
from vidihand.finetune.settings import LOSS_WEIGHTINGS, TIMESTEP_SCHEMES, PhaseSettings

__all__ = [
    "LOSS_WEIGHTINGS",
    "PROBE_SIGMAS",
    "TIMESTEP_SCHEMES",
    "LatentBatches",
    "PhaseSettings",
    "flow_matching_loss",
    "loss_weights",
    "parameter_counts",
    "probe_loss",
    "sample_sigmas",
    "step_generator",
    "train_vace_phase",
    "trainable_vace_parameters",
    "training_sigmas",
]
