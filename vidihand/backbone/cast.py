"""Storing activations in the feature cache's dtype, and what the cast loses (issue 15, point 8).

Real Wan activations can exceed float16's range (max 65504; a value from 65520 up rounds to inf)
or sit below its smallest subnormal (2^-24 ~ 6e-8, flushed to 0). `cast_report` counts both per
(segment, tap), with the per-channel max |x| of the float32 activation, for the item's completion
record; any overflow is a loud warning naming the fix, `extract.dtype=bfloat16` (float32's range,
8 bits of mantissa). bfloat16 has no numpy dtype (and zarr none without ml_dtypes), so the cache
stores its raw 16 bits as uint16 (cache_schema/dtypes.py, shared with the latent cache) and readers view them
back as torch.bfloat16 (`from_cache_array`).
"""

from __future__ import annotations

import logging

import numpy as np
import torch

log = logging.getLogger(__name__)

CACHE_DTYPES = ("float16", "bfloat16", "float32")
_TORCH = {"float16": torch.float16, "bfloat16": torch.bfloat16, "float32": torch.float32}


def torch_dtype(name: str) -> torch.dtype:
    if name not in _TORCH:
        raise ValueError(f"feature-cache dtype {name!r} is not supported; allowed: {CACHE_DTYPES}")
    return _TORCH[name]


def cast_report(activation: torch.Tensor, dtype: str, where: str = "") -> dict:
    """What casting a [C, ...] activation to the cache dtype loses: counts and per-channel max |x|.

    Returns {"dtype", "overflow" (finite values that become inf), "flushed_to_zero" (non-zero values
    that become 0), "nonfinite" (inf/NaN already in the activation), "max_abs", "channel_max_abs"
    (C values, 4 significant digits)}. Logs a warning naming `where` and the fix when anything overflows.
    """
    x = activation.detach().float()
    y = x.to(torch_dtype(dtype))
    finite = torch.isfinite(x)
    overflow = int((torch.isinf(y) & finite).sum())
    flushed = int(((y == 0) & (x != 0)).sum())
    channel_max = x.abs().nan_to_num(posinf=float("inf")).flatten(1).amax(dim=1)
    report = {
        "dtype": dtype,
        "overflow": overflow,
        "flushed_to_zero": flushed,
        "nonfinite": int((~finite).sum()),
        "max_abs": float(channel_max.max()) if channel_max.numel() else 0.0,
        "channel_max_abs": [float(f"{v:.4g}") for v in channel_max.tolist()],
    }
    if overflow:
        worst = int(channel_max.argmax())
        log.warning(
            "%s: %d activation value(s) exceed %s's range (max |x| = %.4g in channel %d) and are stored as inf; "
            "rebuild the cache with extract.dtype=bfloat16 force=true (float32's range)",
            where or "extract",
            overflow,
            dtype,
            report["max_abs"],
            worst,
        )
    return report


def to_cache_array(activation: torch.Tensor, dtype: str) -> np.ndarray:
    """The activation as the cache stores it: float16/float32 as such, bfloat16 as its uint16 bits."""
    y = activation.detach().float().cpu().to(torch_dtype(dtype))
    if dtype == "bfloat16":
        return y.view(torch.int16).numpy().view(np.uint16)
    return y.numpy()


def from_cache_array(array: np.ndarray | torch.Tensor, dtype: str) -> torch.Tensor:
    """A cache array (or a tensor read from one) as a torch tensor of the cache's dtype."""
    t = torch.from_numpy(np.ascontiguousarray(array)) if isinstance(array, np.ndarray) else array
    if dtype == "bfloat16":
        if t.dtype == torch.bfloat16:
            return t
        if isinstance(array, np.ndarray):
            return torch.from_numpy(np.ascontiguousarray(array).view(np.int16)).view(torch.bfloat16)
        return t.view(torch.bfloat16)
    return t
