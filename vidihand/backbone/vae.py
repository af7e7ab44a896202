"""The Wan VAE alone, for the `encode` stage: normalised latents of clips, computed exactly as the
halves of the VACE context are (so fine-tuning reads cached latents and never runs the VAE)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from .conditioning import check_clip_size, frames_to_video, normalized_latents
from .configs import TINY_TRANSFORMER, TINY_VAE


def load_vae(backbone: Mapping, device: str | torch.device = "cpu"):
    """Only the Wan VAE of a backbone config (float32, eval): the encode stage needs no transformer."""
    if backbone.get("source") == "tiny":
        from .models import build_tiny_models

        # The same seeded construction as Backbone.tiny, so the VAE weights are identical.
        _, vae = build_tiny_models(
            backbone.get("transformer") or TINY_TRANSFORMER,
            backbone.get("vae") or TINY_VAE,
            seed=int(backbone.get("seed", 0)),
        )
    else:
        from diffusers import AutoencoderKLWan

        from .folder import check_local_folder

        recorded = backbone.get("weights_sha256")  # the run's identity: a node's staged copy must match it
        folder = check_local_folder(backbone["path"], components=("vae",), weights_sha256=recorded)
        vae = AutoencoderKLWan.from_pretrained(
            str(folder), subfolder="vae", local_files_only=True, use_safetensors=True
        )
    return vae.float().eval().requires_grad_(False).to(device)


class LatentEncoder:
    """Normalised VAE latents of clips, exactly as the VACE context's halves are computed
    (posterior mode, float32 VAE; vidihand.backbone.conditioning)."""

    def __init__(self, vae, patch_size=(1, 2, 2)):
        self.vae = vae
        self.patch_size = tuple(patch_size)
        self.device = next(vae.parameters()).device

    @torch.no_grad()
    def latents(self, frames: np.ndarray) -> np.ndarray:
        """uint8 frames [T, H, W, 3] -> norm(E(clip)) [16, F_lat, H/8, W/8] float32."""
        check_clip_size(self.vae, self.patch_size, *frames.shape[:3])
        video = frames_to_video(frames).to(self.device)
        with torch.autocast(device_type=self.device.type, enabled=False):
            return normalized_latents(self.vae, video)[0].float().cpu().numpy()

    def inactive(self, num_frames: int, height: int, width: int) -> np.ndarray:
        """norm(E(all-zero clip)) [16, F_lat, H/8, W/8]: the context's clip-independent half
        (frames of value 127.5 are the zero video; built directly in [-1, 1])."""
        check_clip_size(self.vae, self.patch_size, num_frames, height, width)
        zeros = torch.zeros(1, 3, num_frames, height, width, device=self.device)
        with torch.no_grad(), torch.autocast(device_type=self.device.type, enabled=False):
            return normalized_latents(self.vae, zeros)[0].float().cpu().numpy()
