"""The backbone wrapper: VACE context, deterministic noise, and multi-tap capture in one sampling pass.

One pass per segment, as WanVACEPipeline samples (UniPC flow matching, 50 steps, shift 5):

    for step i = 0 .. last tap step:
        if i < last:  full transformer call(s) -> velocity -> scheduler.step; capture the taps of step i
        if i == last: one call that stops after the deepest block still needed at this step (no head, no
                      scheduler step, no unconditional call under guidance)

Captured activations are the cond-branch residual stream after base block L, including the VACE hint added at
L when L is a VACE layer (DESIGN §3), returned as [C, F_lat, H_pat, W_pat] per tap name ``L{layer}_s{step}``.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterable, Mapping
from pathlib import Path

import torch

from .conditioning import VaceContextBuilder, check_clip_size, frames_to_video, latent_shape, normalized_latents
from .configs import TINY_TRANSFORMER, TINY_VAE, config_copy
from .forward import blocks_per_call, vace_forward
from .models import (
    apply_vace_checkpoint,
    build_tiny_models,
    cast_transformer,
    load_folder_models,
    tensors_hash,
)
from .sampling import SamplerSettings, Tap, make_scheduler, parse_taps, segment_noise

PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16}


def _plain_config(config: Mapping) -> dict:
    """A model config without diffusers' private keys, with tuples as lists (JSON-ready)."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dict(config).items() if not k.startswith("_")}


def taps_by_step(taps: Iterable[Tap]) -> dict[int, list[int]]:
    """step -> sorted layers captured at that step."""
    plan: dict[int, set[int]] = {}
    for tap in taps:
        plan.setdefault(tap.step, set()).add(tap.layer)
    return {step: sorted(layers) for step, layers in sorted(plan.items())}


class Backbone:
    """Wan2.1-VACE transformer + VAE on one device, ready to extract tap activations.

    precision: "fp32" (float32 weights and compute; the CPU default) or "bf16" (weights cast as
    ``from_pretrained(torch_dtype=bfloat16)`` does, keeping norms/modulation float32, and the transformer run
    under ``torch.autocast(bfloat16)``). The VAE and the sampler always run in float32.
    """

    def __init__(
        self,
        transformer,
        vae,
        *,
        device: str | torch.device = "cpu",
        precision: str = "fp32",
        source: Mapping | None = None,
    ):
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
        self.device = torch.device(device)
        self.precision = precision
        if precision != "fp32":
            cast_transformer(transformer, PRECISIONS[precision])
        self.transformer = transformer.to(self.device).eval().requires_grad_(False)
        if vae.dtype != torch.float32:
            vae = vae.float()  # the Wan VAE encodes in float32 (diffusers' advice; bf16 VAEs misbehave, issue #12141)
        self.vae = vae.to(self.device).eval().requires_grad_(False)
        self.context_builder = VaceContextBuilder(self.vae)
        self.source = dict(source or {"source": "custom"})
        self.vace_checkpoint_hash: str | None = None
        self._weights_hash: str | None = None

    # ----- construction -------------------------------------------------------------------------------------
    @classmethod
    def tiny(
        cls,
        seed: int = 0,
        *,
        device="cpu",
        precision="fp32",
        transformer_config: Mapping | None = None,
        vae_config: Mapping | None = None,
    ) -> Backbone:
        """Seeded random-init tiny model: real depth (30 blocks, VACE at 0, 2, ..., 28), small widths."""
        transformer_config = config_copy(dict(transformer_config or TINY_TRANSFORMER))
        vae_config = config_copy(dict(vae_config or TINY_VAE))
        transformer, vae = build_tiny_models(transformer_config, vae_config, seed=seed)
        return cls(transformer, vae, device=device, precision=precision, source={"source": "tiny", "seed": int(seed)})

    @classmethod
    def from_folder(cls, folder: str | Path, *, device="cpu", precision="fp32", weights_sha256=None) -> Backbone:
        """A diffusers-format Wan2.1-VACE folder (FileNotFoundError listing what is missing); on an
        object store, this node's copy, checked against `weights_sha256` when given."""
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
        transformer, vae = load_folder_models(folder, dtype=PRECISIONS[precision], weights_sha256=weights_sha256)
        # The folder's location is not part of the identity (artifacts must survive being moved): the weights hash is.
        return cls(transformer, vae, device=device, precision=precision, source={"source": "folder"})

    def apply_vace_checkpoint(self, path: str | Path) -> str:
        """Overwrite the VACE branch with a fine-tuned checkpoint; returns its content hash."""
        self.vace_checkpoint_hash = apply_vace_checkpoint(self.transformer, path)
        self._weights_hash = None
        return self.vace_checkpoint_hash

    # ----- facts --------------------------------------------------------------------------------------------
    @property
    def hidden_size(self) -> int:
        config = self.transformer.config
        return int(config.num_attention_heads) * int(config.attention_head_dim)

    @property
    def num_layers(self) -> int:
        return len(self.transformer.blocks)

    @property
    def text_dim(self) -> int:
        return int(self.transformer.config.text_dim)

    def weights_hash(self) -> str:
        """Content hash of the transformer and VAE tensors as they are now (after any cast or checkpoint)."""
        if self._weights_hash is None:
            tensors = {f"transformer.{k}": v for k, v in self.transformer.state_dict().items()}
            tensors.update({f"vae.{k}": v for k, v in self.vae.state_dict().items()})
            self._weights_hash = tensors_hash(tensors)
        return self._weights_hash

    def identity(self) -> dict:
        """Provenance of the backbone: configs, precision, weights hash, fine-tune checkpoint hash."""
        return {
            **self.source,
            "transformer_config": _plain_config(self.transformer.config),
            "vae_config": _plain_config(self.vae.config),
            "precision": self.precision,
            "weights_hash": self.weights_hash(),
            "vace_checkpoint_hash": self.vace_checkpoint_hash,
        }

    def latent_shape(self, num_frames: int, height: int, width: int) -> tuple[int, ...]:
        """[1, 16, F_lat, H/8, W/8]."""
        return latent_shape(self.vae, num_frames, height, width, int(self.transformer.config.in_channels))

    # ----- inputs -------------------------------------------------------------------------------------------
    def vace_context(self, frames) -> torch.Tensor:
        """uint8 frames [T, H, W, 3] -> VACE context [1, 96, F_lat, H/8, W/8] float32 on the device."""
        num_frames, height, width = frames.shape[0], frames.shape[1], frames.shape[2]
        check_clip_size(self.vae, self.transformer.config.patch_size, num_frames, height, width)
        return self.context_builder(frames_to_video(frames).to(self.device))

    @torch.no_grad()
    def encode_latents(self, frames) -> torch.Tensor:
        """Normalised VAE latents x0 of a clip (e.g. the overlay target for fine-tuning): [1, 16, F_lat, H/8, W/8].

        Same encoding as the reactive half of the VACE context (posterior mode, float32 VAE).
        """
        num_frames, height, width = frames.shape[0], frames.shape[1], frames.shape[2]
        check_clip_size(self.vae, self.transformer.config.patch_size, num_frames, height, width)
        with torch.autocast(device_type=self.device.type, enabled=False):
            return normalized_latents(self.vae, frames_to_video(frames).to(self.device)).float()

    def initial_noise(self, segment_id: str, num_frames: int, height: int, width: int, base_seed: int = 0):
        """Deterministic x_T of a segment, [1, 16, F_lat, H/8, W/8] float32 on the CPU (see sampling.segment_seed)."""
        return segment_noise(base_seed, segment_id, self.latent_shape(num_frames, height, width))

    # ----- extraction ---------------------------------------------------------------------------------------
    def _autocast(self):
        if self.precision == "fp32":
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=PRECISIONS[self.precision])

    def transformer_call(self, latents, timestep, text, context, scale=None, capture=(), stop_after_layer=None):
        """One transformer call (``vace_forward``) under this backbone's precision; see forward.py for shapes."""
        with self._autocast():
            return vace_forward(
                self.transformer,
                latents,
                timestep,
                text,
                context,
                conditioning_scale=scale,
                capture_layers=capture,
                stop_after_layer=stop_after_layer,
            )

    @torch.no_grad()
    def extract(
        self,
        context: torch.Tensor,
        prompt_embeds: torch.Tensor,
        taps: Iterable,
        *,
        noise: torch.Tensor,
        sampler: SamplerSettings | Mapping | None = None,
        negative_prompt_embeds: torch.Tensor | None = None,
        early_exit: bool = True,
        out_dtype: torch.dtype = torch.float32,
        out_device: str | torch.device = "cpu",
    ) -> dict[str, torch.Tensor]:
        """Capture every tap in one sampling pass.

        context:                [1, 96, F_lat, H_lat, W_lat] from ``vace_context``
        prompt_embeds:          [1, S, text_dim] fixed prompt embedding (S = 512)
        taps:                   tap names ("L15_s34"), (layer, step) pairs or Taps
        noise:                  [1, 16, F_lat, H_lat, W_lat] initial latents x_T (``initial_noise``)
        negative_prompt_embeds: [1, S, text_dim], required when the sampler's guidance_scale > 1
        early_exit:             False runs the last call through the whole model (same activations; for checks)
        returns                 {tap name: [C, F_lat, H_pat, W_pat]} in ``out_dtype`` on ``out_device``
        """
        if not isinstance(sampler, SamplerSettings):
            sampler = SamplerSettings.from_dict(sampler)
        taps = parse_taps(taps, self.num_layers, sampler.num_steps)
        if noise.shape != context.shape[:1] + (self.transformer.config.in_channels,) + context.shape[2:]:
            raise ValueError(f"noise {list(noise.shape)} does not match the context grid {list(context.shape)}")
        if prompt_embeds.ndim != 3 or prompt_embeds.shape[-1] != self.text_dim:
            raise ValueError(f"prompt_embeds must be [1, S, {self.text_dim}], got {list(prompt_embeds.shape)}")
        if sampler.uses_guidance and negative_prompt_embeds is None:
            raise ValueError(f"guidance_scale={sampler.guidance_scale} > 1 needs negative_prompt_embeds")

        device = self.device
        compute_dtype = PRECISIONS[self.precision]
        scheduler = make_scheduler(sampler.num_steps, sampler.shift, device=device)
        scale = torch.full(
            (len(self.transformer.config.vace_layers),),
            float(sampler.conditioning_scale),
            dtype=compute_dtype,
            device=device,
        )
        context = context.to(device)
        text = prompt_embeds.to(device)
        negative = negative_prompt_embeds.to(device) if sampler.uses_guidance else None
        latents = noise.to(device=device, dtype=torch.float32)

        plan = taps_by_step(taps)
        last_step = max(plan)
        captured: dict[str, torch.Tensor] = {}
        for step, t in enumerate(scheduler.timesteps[: last_step + 1]):
            layers = plan.get(step, [])
            final = step == last_step
            timestep = t.expand(latents.shape[0])
            stop = max(layers) if (final and early_exit) else None
            cond = self.transformer_call(latents, timestep, text, context, scale, capture=layers, stop_after_layer=stop)
            for layer, grid in cond.residuals.items():
                captured[Tap(layer, step).name] = grid[0]  # batch element 0: [C, F, H, W]
            if final:
                break
            velocity = cond.velocity.float()
            if negative is not None:  # the pipeline's order: cond first, then uncond, then the CFG mix
                uncond = self.transformer_call(latents, timestep, negative, context, scale).velocity.float()
                velocity = uncond + sampler.guidance_scale * (velocity - uncond)
            latents = scheduler.step(velocity, t, latents, return_dict=False)[0]

        return {tap.name: captured[tap.name].to(device=out_device, dtype=out_dtype) for tap in taps}

    def extract_segment(
        self,
        frames,
        segment_id: str,
        prompt_embeds: torch.Tensor,
        taps: Iterable,
        *,
        sampler: SamplerSettings | Mapping | None = None,
        timings: dict[str, float] | None = None,
        **kwargs,
    ) -> dict[str, torch.Tensor]:
        """Frames [T, H, W, 3] uint8 of one segment -> {tap name: [C, F_lat, H_pat, W_pat]}.

        `timings`, when given, gains the seconds spent here (instrumentation only, e.g. for
        benchmarks/infer.py): `vace_context` (VAE-encoding the control video and mask) and
        `sampling` (the noise and the denoising steps up to the last tap).
        """
        if not isinstance(sampler, SamplerSettings):
            sampler = SamplerSettings.from_dict(sampler)
        num_frames, height, width = frames.shape[:3]
        t0 = time.perf_counter()
        context = self.vace_context(frames)
        t1 = time.perf_counter()
        noise = self.initial_noise(segment_id, num_frames, height, width, base_seed=sampler.base_seed)
        out = self.extract(context, prompt_embeds, taps, noise=noise, sampler=sampler, **kwargs)
        if timings is not None:
            timings["vace_context"] = timings.get("vace_context", 0.0) + t1 - t0
            timings["sampling"] = timings.get("sampling", 0.0) + time.perf_counter() - t1
        return out

    # ----- cost model (for benchmarks) ----------------------------------------------------------------------
    def pass_block_count(self, taps: Iterable, num_steps: int, guidance: bool = False, early_exit: bool = True) -> int:
        """Transformer blocks (base + VACE) one ``extract`` pass runs."""
        plan = taps_by_step(parse_taps(taps, self.num_layers, num_steps))
        last = max(plan)
        full = blocks_per_call(self.transformer)
        final = blocks_per_call(self.transformer, max(plan[last]) if early_exit else None)
        return last * full * (2 if guidance else 1) + final

    def pipeline_block_count(self, num_steps: int, guidance: bool = False) -> int:
        """Transformer blocks a full WanVACEPipeline run executes."""
        return num_steps * blocks_per_call(self.transformer) * (2 if guidance else 1)
