"""Frame preprocessing shared by every dataset.

Resize to a fixed height keeping the aspect ratio (intrinsics scaled), then pad right/bottom
with black to multiples of 16 — one backbone token per 16 × 16 pixels — (intrinsics unchanged:
padding adds pixels after the image, it moves no pixel). The unpadded size is what metrics use
as the image bounds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from vidihand.conventions import PATCH_SIZE, VAE_SPATIAL_STRIDE, VAE_TEMPORAL_STRIDE

from .base import Intrinsics

TOKEN_PIXELS = VAE_SPATIAL_STRIDE * PATCH_SIZE[1]  # 16: the side of the square one token covers


@dataclass(frozen=True)
class FrameGeometry:
    """Where a source frame lands after preprocessing."""

    width: int  # resized, unpadded
    height: int
    padded_width: int
    padded_height: int
    scale_x: float
    scale_y: float


def _round_up(value: int, multiple: int) -> int:
    return -(-value // multiple) * multiple


def frame_geometry(width: int, height: int, target_height: int, pad_multiple: int = TOKEN_PIXELS) -> FrameGeometry:
    """Sizes after resizing a frame to `target_height` rows and padding.

    Args:
        width: source frame width (px).
        height: source frame height (px).
        target_height: rows after resizing.
        pad_multiple: the padded width and height are multiples of this.
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"invalid frame size {width}x{height}")
    new_h = int(target_height)
    # Width to the nearest even number, as ffmpeg's `scale=-2:H` does: HOI4D's 1920×1080 →
    # 854×480, the size the paper reports (853.3 rounds to 854, not 853).
    new_w = max(2, 2 * int(math.floor(width * new_h / height / 2 + 0.5)))
    return FrameGeometry(
        width=new_w,
        height=new_h,
        padded_width=_round_up(new_w, pad_multiple),
        padded_height=_round_up(new_h, pad_multiple),
        # Per-axis scales from the integer sizes, so a pixel edge maps exactly to a pixel edge.
        scale_x=new_w / width,
        scale_y=new_h / height,
    )


def preprocess_frame(frame: np.ndarray, geometry: FrameGeometry) -> np.ndarray:
    """Resize (area filter when shrinking) and pad one frame.

    Args:
        frame: [H, W, 3] uint8 source frame.
        geometry: its `frame_geometry`.

    Returns:
        [H_pad, W_pad, 3] uint8.
    """
    h, w = frame.shape[:2]
    if (w, h) != (geometry.width, geometry.height):
        shrinking = geometry.width < w
        frame = cv2.resize(
            frame, (geometry.width, geometry.height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
        )
    out = np.zeros((geometry.padded_height, geometry.padded_width, 3), dtype=np.uint8)
    out[: geometry.height, : geometry.width] = frame
    return out


def preprocess_intrinsics(k: Intrinsics, geometry: FrameGeometry) -> Intrinsics:
    return k.scaled(geometry.scale_x, geometry.scale_y)


def check_segment_length(num_frames: int) -> None:
    """Segments must hold 4k+1 frames: the Wan VAE maps them to k+1 latent frames."""
    if num_frames < 1 or (num_frames - 1) % VAE_TEMPORAL_STRIDE != 0:
        raise ValueError(
            f"segment.num_frames={num_frames} is not of the form 4k+1 (e.g. 17, 33, 81): the Wan VAE "
            "compresses time 4x after the first frame"
        )
