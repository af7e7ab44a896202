"""The lens models of the real dataset sources, side by side: where each puts a ray on the raw
sensor, and the maps that warp its raw frames to the pinhole camera the Source contract asks for.

- OpenCV's "rational" model with 8 coefficients `[k1, k2, p1, p2, k3, k4, k5, k6]` — ARCTIC's
  `dist8` (its `distort_pts3d_all` is this model term by term). Frames are undistorted to the
  pinhole camera with the *same* K: every output pixel is carried back through the distortion to
  the raw image and sampled there, so output pixel (u, v) sees exactly the ray u = fx·x/z + cx,
  v = fy·y/z + cy (pixel centres at integers, no half-pixel shift, as `cv2.remap` samples).
- Meta's FISHEYE624 — HOT3D's Aria and Quest cameras: an arctan projection then 6 radial, 2
  tangential and 4 thin-prism terms. Frames are warped to a linear camera the HOT3D source chooses
  (`vidihand.sources.hot3d.output_camera`), through the rays of its pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .base import SourceError

# =========================================================================== OpenCV rational (ARCTIC)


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


def rational_undistortion_maps(
    K: np.ndarray, dist8: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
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


class RationalUndistorter:
    """Undistorts frames of one rational-model camera; the (expensive, full-resolution) maps are built once."""

    def __init__(self, K: np.ndarray, dist8: np.ndarray, width: int, height: int):
        self.size = (int(width), int(height))
        self.identity = not np.any(np.asarray(dist8, dtype=np.float64))
        if not self.identity:
            map_x, map_y = rational_undistortion_maps(K, dist8, width, height)
            # Fixed-point maps remap about twice as fast as float ones, to 1/32 pixel.
            self.maps = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if self.identity:
            return image
        # Rays the raw image did not see come out black rather than smeared edge pixels.
        return cv2.remap(
            image, self.maps[0], self.maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )


# =========================================================================== FISHEYE624 (HOT3D)


@dataclass(frozen=True)
class Fisheye624:
    """Meta's FISHEYE624 ("OVR624") model: arctan projection, 6 radial, 2 tangential, 4 thin-prism."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    coeffs: tuple  # k1…k6, p1, p2, s1…s4

    @classmethod
    def from_calibration(cls, calib: dict, where: str) -> Fisheye624:
        try:
            model = calib["projection_model_type"]
            params = [float(p) for p in calib["projection_params"]]
            width, height = int(calib["image_width"]), int(calib["image_height"])
        except (KeyError, TypeError, ValueError) as exc:
            raise SourceError(
                f"{where}: calibration lacks projection_model_type / projection_params / "
                f"image_width / image_height ({exc!r}); the clip is damaged — download it again"
            ) from None
        if model != "CameraModelType.FISHEYE624":
            raise SourceError(f"{where}: projection model {model!r}, expected CameraModelType.FISHEYE624")
        # Aria files store one focal length (15 values: f, cx, cy, 12 coefficients); Quest files two.
        if len(params) == 15:
            fx = fy = params[0]
            cx, cy, coeffs = params[1], params[2], params[3:]
        elif len(params) == 16:
            fx, fy, cx, cy, coeffs = params[0], params[1], params[2], params[3], params[4:]
        else:
            raise SourceError(f"{where}: FISHEYE624 needs 15 or 16 projection_params, found {len(params)}")
        if not (fx > 0 and fy > 0 and width > 0 and height > 0 and np.all(np.isfinite(params))):
            raise SourceError(f"{where}: invalid calibration (f=({fx}, {fy}), size {width}x{height})")
        return cls(width, height, fx, fy, cx, cy, tuple(coeffs))

    def project(self, points: np.ndarray) -> np.ndarray:
        """Camera-frame points or rays [..., 3] → pixels [..., 2] (integer pixel centres, like OpenCV)."""
        return self.distort(arctan_projection(points))

    def distort(self, uv: np.ndarray) -> np.ndarray:
        """Arctan-projected points [..., 2] (radians) → pixels [..., 2]."""
        u, v = uv[..., 0], uv[..., 1]
        k, (p1, p2), (s1, s2, s3, s4) = self.coeffs[:6], self.coeffs[6:8], self.coeffs[8:12]
        r2 = np.minimum(u * u + v * v, np.pi**2)  # the polynomial is only fitted up to θ = π
        radial = 1.0 + r2 * (k[0] + r2 * (k[1] + r2 * (k[2] + r2 * (k[3] + r2 * (k[4] + r2 * k[5])))))
        u, v = u * radial, v * radial
        # Tangential and thin-prism terms, both evaluated at the radially distorted point.
        r2 = u * u + v * v
        du = 2 * p2 * u * v + p1 * (r2 + 2 * u * u) + s1 * r2 + s2 * r2 * r2
        dv = 2 * p1 * u * v + p2 * (r2 + 2 * v * v) + s3 * r2 + s4 * r2 * r2
        return np.stack([self.fx * (u + du) + self.cx, self.fy * (v + dv) + self.cy], axis=-1)


def arctan_projection(points: np.ndarray) -> np.ndarray:
    """[..., 3] → [..., 2]: the ray's direction in the image plane, scaled to its angle from +z (radians)."""
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    r = np.hypot(x, y)
    scale = np.arctan2(r, z) / np.maximum(r, 1e-300)  # → 1/z on the axis, where r = 0
    return np.stack([x * scale, y * scale], axis=-1)


def fisheye624_undistortion_maps(fisheye: Fisheye624, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps [H_out, W_out] float32: where every output pixel lies in the fisheye image.

    Args:
        fisheye: the frame's calibration.
        rays: [H_out, W_out, 2] arctan projections of the output pixels' rays in the fisheye
            camera's frame (`vidihand.sources.hot3d.output_rays`).
    """
    src = fisheye.distort(rays)
    return src[..., 0].astype(np.float32), src[..., 1].astype(np.float32)


# =========================================================================== OpenCV fisheye (Kannala–Brandt)


def kannala_brandt_undistortion_maps(
    K: np.ndarray, k4: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel of the pinhole output (camera matrix K), where to sample the raw fisheye image
    of OpenCV's fisheye model (`cv2.fisheye`, Kannala–Brandt) with the same K: a ray at angle
    θ = atan(r) from the axis (r² = x² + y²) lands at θd = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸),
    i.e. at (θd / r) · (x, y) before K.

    Args:
        K: [3, 3] camera matrix, shared by the raw and the pinhole image.
        k4: [4] coefficients k1..k4.
        width, height: output size (px).

    Returns:
        (map_x, map_y), each [height, width] float32, for `cv2.remap`.
    """
    K = np.asarray(K, dtype=np.float64)
    k1, k2, k3, k4_ = (float(c) for c in np.asarray(k4, dtype=np.float64).reshape(4))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    x, y = (u - cx) / fx, (v - cy) / fy
    r = np.hypot(x, y)
    theta = np.arctan(r)
    t2 = theta * theta
    theta_d = theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4_))))
    scale = np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 1.0)  # the axis maps to itself
    return (fx * x * scale + cx).astype(np.float32), (fy * y * scale + cy).astype(np.float32)
