"""The backbone-comparison rows of the paper (tex:375: "Pretrained T2V", "Randomly initialised",
DINOv3-H+) as backbone-config switches of the real architecture.

* ``extraction: noised_latents`` — the pretrained text-to-video model read the way a T2V model can
  be read: the clip's *own* VAE latents x0, noised to the tap's sigma on the sampler's schedule,
  x_sigma = (1 - sigma) x0 + sigma eps (eps: the segment's seeded noise), then ONE transformer call
  at the tap's timestep. No sampling trajectory and no VACE context: the VACE hints are switched
  off (context zeros, every hint scaled by 0), leaving the base DiT blocks, which VACE's context
  adapter training keeps frozen, i.e. the base text-to-video transformer.
* ``random_init: true`` — the transformer of the same architecture (its config) with freshly
  initialised weights (seeded by ``random_seed``); the VAE stays pretrained, so the inputs are the
  same latents and only what the transformer learned is removed.
* ``source: dinov3`` — refused with what is missing (weights and an adapter this repository has not).

``extraction: sample`` (the default) is ViDiHand's own: a VACE sampling pass stopped at the tap.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping

import torch

from vidihand.conventions import DINOV3_MISSING, EXTRACTION_MODES  # noqa: F401 — light: config validation reads them

from .extractor import Backbone, taps_by_step
from .sampling import SamplerSettings, Tap, make_scheduler, parse_taps


def extraction_mode(config: Mapping) -> str:
    """The backbone config's extraction mode (ValueError naming the allowed ones)."""
    mode = str(config.get("extraction") or "sample")
    if mode not in EXTRACTION_MODES:
        raise ValueError(f"backbone.extraction={mode!r}; allowed: {EXTRACTION_MODES}")
    return mode


def extraction_provenance(config: Mapping) -> dict:
    """What the comparison switches add to a feature cache's provenance ({} for ViDiHand's own path,
    so existing caches keep their identity)."""
    out = {}
    if extraction_mode(config) != "sample":
        out["extraction"] = extraction_mode(config)
    if config.get("random_init"):
        out["random_init"] = {"seed": int(config.get("random_seed", 0))}
    return out


def randomly_initialised(transformer: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """A transformer of the same class and config with fresh, seeded default initialisation (float32)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        fresh = type(transformer).from_config(transformer.config)
    return fresh.float()


@torch.no_grad()
def extract_noised_latents(
    backbone: Backbone,
    frames,
    segment_id: str,
    prompt_embeds: torch.Tensor,
    taps: Iterable,
    *,
    sampler: SamplerSettings | Mapping | None = None,
    out_dtype: torch.dtype = torch.float32,
) -> dict[str, torch.Tensor]:
    """The "Pretrained T2V" features of one segment: {tap: [C, F_lat, H_pat, W_pat]} (see the module docstring).

    One call per distinct tap step (a tap's step only picks its sigma/timestep here), each stopped after
    the deepest block tapped at that step.
    """
    if not isinstance(sampler, SamplerSettings):
        sampler = SamplerSettings.from_dict(sampler)
    taps = parse_taps(taps, backbone.num_layers, sampler.num_steps)
    num_frames, height, width = frames.shape[:3]
    x0 = backbone.encode_latents(frames)  # [1, 16, F, H, W] float32 on the device
    noise = backbone.initial_noise(segment_id, num_frames, height, width, base_seed=sampler.base_seed).to(x0.device)
    scheduler = make_scheduler(sampler.num_steps, sampler.shift, device=x0.device)
    config = backbone.transformer.config
    context = x0.new_zeros((1, int(config.vace_in_channels)) + tuple(x0.shape[2:]))  # no VACE context ...
    scale = x0.new_zeros(len(config.vace_layers))  # ... and every hint scaled by 0
    text = prompt_embeds.to(x0.device)
    out: dict[str, torch.Tensor] = {}
    for step, layers in taps_by_step(taps).items():
        sigma = float(scheduler.sigmas[step])
        x_sigma = (1.0 - sigma) * x0 + sigma * noise
        timestep = scheduler.timesteps[step].expand(1)
        result = backbone.transformer_call(
            x_sigma, timestep, text, context, scale, capture=layers, stop_after_layer=max(layers)
        )
        for layer, grid in result.residuals.items():
            out[Tap(layer, step).name] = grid[0]
    return {tap.name: out[tap.name].to(device="cpu", dtype=out_dtype) for tap in taps}


def extract_features(backbone: Backbone, frames, segment_id: str, prompt_embeds, taps, *, sampler=None, **kwargs):
    """The extract stage's one call per segment: ViDiHand's sampling pass (``Backbone.extract_segment``)
    or, for a backbone built with ``extraction: noised_latents``, `extract_noised_latents`."""
    if getattr(backbone, "extraction", "sample") == "noised_latents":
        return extract_noised_latents(backbone, frames, segment_id, prompt_embeds, taps, sampler=sampler, **kwargs)
    return backbone.extract_segment(frames, segment_id, prompt_embeds, taps, sampler=sampler, **kwargs)
