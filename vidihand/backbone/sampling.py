"""Taps, the flow-matching sampling schedule, and per-segment deterministic noise.

A tap is (layer, step) (DESIGN §3): ``layer`` is the 0-based base-DiT block whose residual stream is read
(after the VACE hint of that block, if any), ``step`` the 0-based index into the ``num_steps`` schedule whose
transformer call is read. Its name is ``L{layer}_s{step}``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import re
from collections.abc import Iterable

import torch
from diffusers import UniPCMultistepScheduler

from .configs import SAMPLER_DEFAULTS

_TAP_NAME = re.compile(r"^L(\d+)_s(\d+)$")


@dataclasses.dataclass(frozen=True, order=True)
class Tap:
    layer: int
    step: int

    @property
    def name(self) -> str:
        return f"L{self.layer}_s{self.step}"

    @classmethod
    def parse(cls, tap: Tap | str | tuple[int, int]) -> Tap:
        """Accepts a Tap, a name ``"L15_s34"`` or a pair ``(15, 34)``."""
        if isinstance(tap, Tap):
            return tap
        if isinstance(tap, str):
            match = _TAP_NAME.match(tap.strip())
            if match is None:
                raise ValueError(f"tap name {tap!r} is not of the form 'L<layer>_s<step>' (e.g. 'L15_s34')")
            return cls(int(match.group(1)), int(match.group(2)))
        layer, step = tap
        return cls(int(layer), int(step))


def parse_taps(taps: Iterable, num_layers: int, num_steps: int) -> list[Tap]:
    """Validated, de-duplicated taps, sorted by (layer, step)."""
    parsed = sorted({Tap.parse(t) for t in taps})
    if not parsed:
        raise ValueError("no taps given: pass at least one, e.g. ['L15_s34']")
    bad = [t.name for t in parsed if not (0 <= t.layer < num_layers and 0 <= t.step < num_steps)]
    if bad:
        raise ValueError(
            f"taps {bad} are out of range: layers must be in 0..{num_layers - 1} (base DiT blocks) "
            f"and steps in 0..{num_steps - 1} (the schedule has {num_steps} steps)"
        )
    return parsed


@dataclasses.dataclass(frozen=True)
class SamplerSettings:
    """Everything about the sampling pass that determines the features' bytes (besides weights and inputs)."""

    num_steps: int = SAMPLER_DEFAULTS["num_steps"]
    shift: float = SAMPLER_DEFAULTS["shift"]
    guidance_scale: float = SAMPLER_DEFAULTS["guidance_scale"]
    base_seed: int = SAMPLER_DEFAULTS["base_seed"]
    conditioning_scale: float = SAMPLER_DEFAULTS["conditioning_scale"]

    @property
    def uses_guidance(self) -> bool:
        # The pipeline's rule: classifier-free guidance is on when guidance_scale > 1.
        return self.guidance_scale > 1.0

    @classmethod
    def from_dict(cls, values: dict | None) -> SamplerSettings:
        values = dict(values or {})
        unknown = set(values) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"unknown sampler settings {sorted(unknown)}; known: {sorted(SAMPLER_DEFAULTS)}")
        return cls(**values)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def make_scheduler(num_steps: int, shift: float, device: torch.device | str | None = None) -> UniPCMultistepScheduler:
    """A fresh UniPC flow-matching scheduler with its timesteps set (UniPC is multistep, so never reuse one).

    Same construction as the published Wan2.1-VACE scheduler with flow_shift overridden (DESIGN §3).
    """
    scheduler = UniPCMultistepScheduler(
        prediction_type="flow_prediction", use_flow_sigmas=True, num_train_timesteps=1000, flow_shift=float(shift)
    )
    scheduler.set_timesteps(int(num_steps), device=device)
    return scheduler


def schedule_provenance(sampler: SamplerSettings, taps: Iterable | None = None) -> dict:
    """The exact schedule for the cache's provenance: timesteps (int, what the model sees) and sigmas.

    ``sigmas`` has ``num_steps + 1`` entries (the scheduler appends the final 0).
    """
    scheduler = make_scheduler(sampler.num_steps, sampler.shift)
    record = {
        "scheduler": "UniPCMultistepScheduler",
        "prediction_type": "flow_prediction",
        "use_flow_sigmas": True,
        "flow_shift": float(sampler.shift),
        "num_steps": int(sampler.num_steps),
        "timesteps": [int(t) for t in scheduler.timesteps.tolist()],
        "sigmas": [float(s) for s in scheduler.sigmas.tolist()],
    }
    if taps is not None:
        record["taps"] = {
            tap.name: {
                "layer": tap.layer,
                "step": tap.step,
                "tau": tap.step / sampler.num_steps,  # DESIGN §3: tau = step / num_steps
                "timestep": record["timesteps"][tap.step],
                "sigma": record["sigmas"][tap.step],
            }
            for tap in (Tap.parse(t) for t in taps)
        }
    return record


def segment_seed(base_seed: int, segment_id: str) -> int:
    """A 63-bit seed from SHA-256 of (base_seed, segment_id): stable across processes and machines.

    Python's ``hash()`` is salted per process, so it must never be used here (DESIGN §3).
    """
    message = f"vidihand-noise:{int(base_seed)}:{segment_id}".encode()
    return int.from_bytes(hashlib.sha256(message).digest()[:8], "big") & ((1 << 63) - 1)


def segment_noise(base_seed: int, segment_id: str, shape: tuple[int, ...]) -> torch.Tensor:
    """Initial latent noise of one segment, float32 on the CPU.

    Drawn with a CPU generator whatever the compute device, so the noise is the same bytes on any machine.
    shape: [1, 16, F_lat, H/8, W/8]
    """
    generator = torch.Generator(device="cpu").manual_seed(segment_seed(base_seed, segment_id))
    return torch.randn(tuple(shape), generator=generator, dtype=torch.float32)
