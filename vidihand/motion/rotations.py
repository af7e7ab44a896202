"""Rotation matrices to the parameterisations animation files store: quaternions (glTF), Euler angles (BVH)."""

from __future__ import annotations

import numpy as np

from vidihand.hands.geometry import axis_angle_to_matrix, matrix_to_axis_angle


def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """[..., 3, 3] the closest rotation to each matrix (SVD): stored float32 matrices are orthonormal
    only to about 1e-7, and a quaternion or an Euler triple can only hold a rotation."""
    u, _, vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(u @ vt))
    u[..., :, -1] *= d[..., None]
    return u @ vt


def matrix_to_quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """[..., 3, 3] → [..., 4] unit quaternions (x, y, z, w), glTF's order, w ≥ 0.

    Through the project's axis-angle (accurate near 0 and near π): q = (sin(θ/2)·n, cos(θ/2)).
    """
    aa = matrix_to_axis_angle(np.asarray(R, dtype=np.float64))
    theta = np.linalg.norm(aa, axis=-1, keepdims=True)
    # sin(θ/2)/θ, with its limit 1/2 at θ = 0
    half = np.where(theta > 1e-12, np.sin(theta / 2) / np.maximum(theta, 1e-12), 0.5)
    return np.concatenate([aa * half, np.cos(theta / 2)], axis=-1)


def quaternion_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """[..., 4] (x, y, z, w) → [..., 3, 3]; the quaternion is normalised first, as glTF viewers do."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _axis_rotation(axis: str, angle: np.ndarray) -> np.ndarray:
    aa = np.zeros(angle.shape + (3,))
    aa[..., "XYZ".index(axis)] = angle
    return axis_angle_to_matrix(aa)


def euler_to_matrix(angles_deg: np.ndarray, order: str) -> np.ndarray:
    """[..., 3] angles in degrees, applied as BVH does: R = R_{order[0]} · R_{order[1]} · R_{order[2]}."""
    a = np.radians(np.asarray(angles_deg, dtype=np.float64))
    R = _axis_rotation(order[0], a[..., 0])
    for k in (1, 2):
        R = R @ _axis_rotation(order[k], a[..., k])
    return R


def matrix_to_euler(R: np.ndarray, order: str = "ZXY") -> np.ndarray:
    """[..., 3, 3] → [..., 3] degrees with R = R_{order[0]}·R_{order[1]}·R_{order[2]} (BVH channel order).

    Any of the six orders of distinct axes: with i, j, k the axes in order and s the sign of the
    permutation, the middle angle is asin(s·R[i, k]) and the outer ones come from the remaining
    entries of row i and column k. At gimbal lock (|middle| = 90°) the last angle is set to 0 and
    the first takes the whole rotation about the shared axis, so the triple still reproduces R.
    """
    i, j, k = ("XYZ".index(c) for c in order)
    s = 1.0 if (j - i) % 3 == 1 else -1.0  # an even permutation (XYZ, YZX, ZXY) or an odd one
    R = np.asarray(R, dtype=np.float64)
    sin_b = np.clip(s * R[..., i, k], -1.0, 1.0)
    b = np.arcsin(sin_b)
    locked = np.abs(sin_b) > 1 - 1e-10
    a = np.arctan2(-s * R[..., j, k], R[..., k, k])
    c = np.arctan2(-s * R[..., i, j], R[..., i, i])
    # Locked: only a ± c is defined; with c = 0, R·R_j(b)ᵀ = R_i(a), whose (k, j) entry is s·sin(a)
    M = R @ np.swapaxes(_axis_rotation(order[1], b), -1, -2)
    a_locked = np.arctan2(s * M[..., k, j], M[..., j, j])
    a = np.where(locked, a_locked, a)
    c = np.where(locked, 0.0, c)
    return np.degrees(np.stack([a, b, c], axis=-1))
