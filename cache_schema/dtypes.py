"""Storage dtypes of the latent and feature caches, and bfloat16 on disk.

zarr and numpy have no bfloat16. A bfloat16 cache stores the upper 16 bits of each float32 as
uint16 — exactly torch's bfloat16 bit pattern — and says so in its `dtype` attribute; readers
view the bits back (torch: `.view(torch.bfloat16)`, numpy: `from_bfloat16_bits` to float32,
which holds every bfloat16 value exactly). One convention for both caches, defined here.
"""

from __future__ import annotations

import numpy as np

CACHE_DTYPES = ("float32", "float16", "bfloat16")
STORAGE_DTYPES = {"float32": "float32", "float16": "float16", "bfloat16": "uint16"}


def to_bfloat16_bits(array: np.ndarray) -> np.ndarray:
    """float32 -> bfloat16 bit patterns (uint16), rounded to nearest even as torch rounds; NaN
    stays NaN (rounding its low mantissa bits away could otherwise make it infinity)."""
    values = np.ascontiguousarray(array, dtype=np.float32)
    bits = values.view(np.uint32).astype(np.uint64)
    rounded = ((bits + 0x7FFF + ((bits >> 16) & 1)) >> 16).astype(np.uint16)
    return np.where(np.isnan(values), np.uint16(0x7FC0), rounded)


def from_bfloat16_bits(bits: np.ndarray) -> np.ndarray:
    """bfloat16 bit patterns (uint16) -> float32, exactly."""
    return (np.asarray(bits, dtype=np.uint16).astype(np.uint32) << 16).view(np.float32)
