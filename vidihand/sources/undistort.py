"""Lens undistortion for the real dataset sources: their frames must come out pinhole.

OpenCV's "rational" lens model with 8 coefficients `[k1, k2, p1, p2, k3, k4, k5, k6]` — ARCTIC's
`dist8` (its `distort_pts3d_all` is this model term by term). We undistort to the pinhole camera
with the *same* K: every output pixel is carried back through the distortion to the raw image and
sampled there, so output pixel (u, v) sees exactly the ray u = fx·x/z + cx, v = fy·y/z + cy
(pixel centres at integers, no half-pixel shift, as `cv2.remap` samples).
"""

from __future__ import annotations

import cv2
import numpy as np


def rational_distort(xy: np.ndarray, dist8: np.ndarray) -> np.ndarray:
    """Where the rational lens model puts normalised undistorted image points.

    With r² = x² + y² and radial = (1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶):
    x' = x·radial + 2 p1 x y + p2 (r² + 2x²), y' = y·radial + p1 (r² + 2y²) + 2 p2 x y.

    Args:
        xy: [N, 2] normalised undistorted points (x/z, y/z).
        dist8: [8] coefficients [k1, k2, p1, p2, k3, k4, k5, k6] (OpenCV order).

    Returns:
        [N, 2] distorted normalised points.
    """
    k1, k2, p1, p2, k3, k4, k5, k6 = (float(c) for c in np.asarray(dist8, dtype=np.float64).reshape(8))
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def undistortion_maps(K: np.ndarray, dist8: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel of the pinhole output, where to sample the raw distorted image.

    Args:
        K: [3, 3] camera matrix, shared by the raw and the pinhole image.
        dist8: [8] rational-model coefficients (see `rational_distort`).
        width: output width (px).
        height: output height (px).

    Returns:
        (map_x, map_y), each [height, width] float32, for `cv2.remap`.
    """
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    xy = np.stack([(u.ravel() - cx) / fx, (v.ravel() - cy) / fy], axis=1)  # the output pixel's ray
    xd = rational_distort(xy, dist8)  # where the lens put that ray on the raw sensor
    map_x = (fx * xd[:, 0] + cx).reshape(height, width).astype(np.float32)
    map_y = (fy * xd[:, 1] + cy).reshape(height, width).astype(np.float32)
    return map_x, map_y


class Undistorter:
    """Undistorts frames of one camera; the (expensive, full-resolution) maps are built once."""

    def __init__(self, K: np.ndarray, dist8: np.ndarray, width: int, height: int):
        self.size = (int(width), int(height))
        self.identity = not np.any(np.asarray(dist8, dtype=np.float64))
        if not self.identity:
            map_x, map_y = undistortion_maps(K, dist8, width, height)
            # Fixed-point maps remap about twice as fast as float ones, to 1/32 pixel.
            self.maps = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if self.identity:
            return image
        # Rays the raw image did not see come out black rather than smeared edge pixels.
        return cv2.remap(
            image, self.maps[0], self.maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
