"""Rotations, projection, Procrustes alignment and the mixed-projection in-plane solve.

Conventions: OpenCV camera frame (x right, y down, z forward), meters, K = (fx, fy, cx, cy),
u = fx·x/z + cx with no half-pixel shift, rotations as 3×3 matrices, 6D = the first two *columns* of R.

Every public function takes torch tensors; the ones marked "np or torch" also take numpy arrays
and then return numpy arrays (computed in torch, in the input's float precision).
"""

from __future__ import annotations

import functools

import numpy as np
import torch
import torch.nn.functional as F

__all__ = [
    "rot6d_to_matrix",
    "matrix_to_rot6d",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "geodesic_distance",
    "project_points",
    "procrustes_align",
    "solve_inplane_translation",
]


def _np_or_torch(fn):
    """Let `fn` (written for tensors) take numpy arrays too.

    The type of the first argument decides the output: numpy in, numpy out; a tensor first keeps
    the result a tensor (with its graph), and numpy companions join it on its device.
    """

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        values = list(args) + list(kwargs.values())
        if not any(isinstance(a, np.ndarray) for a in values):
            return fn(*args, **kwargs)
        first = args[0] if args else next(iter(kwargs.values()))
        device = first.device if isinstance(first, torch.Tensor) else None

        def to_t(a):
            if isinstance(a, np.ndarray):
                # Integer/bool arrays (masks) keep their meaning; floats keep their precision.
                t = torch.from_numpy(np.ascontiguousarray(a))
                return t if device is None else t.to(device)
            return a

        out = fn(*[to_t(a) for a in args], **{k: to_t(v) for k, v in kwargs.items()})
        return out if isinstance(first, torch.Tensor) else out.detach().cpu().numpy()

    return wrapper


def _float(x: torch.Tensor) -> torch.Tensor:
    return x if x.is_floating_point() else x.to(torch.get_default_dtype())


# --------------------------------------------------------------------------- rotations


@_np_or_torch
def rot6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """6D rotation → matrix by Gram–Schmidt.

    Args:
        x: [..., 6], x[..., 0:3] the (unnormalised) first column and x[..., 3:6] the second.

    Returns:
        R [..., 3, 3] with columns (b1, b2, b1 × b2).
    """
    a1, a2 = x[..., 0:3], x[..., 3:6]
    b1 = F.normalize(a1, dim=-1)
    # Remove the b1 component of a2 so b2 ⟂ b1; the cross product then completes a right-handed frame.
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


@_np_or_torch
def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """Matrix → 6D rotation.

    Args:
        R: [..., 3, 3] rotations.

    Returns:
        [..., 6] = (first column, second column).
    """
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def _skew(v: torch.Tensor) -> torch.Tensor:
    """v: [..., 3] → the cross-product matrix [v]× : [..., 3, 3]."""
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v.unbind(-1)
    return torch.stack(
        [
            torch.stack([zero, -z, y], -1),
            torch.stack([z, zero, -x], -1),
            torch.stack([-y, x, zero], -1),
        ],
        dim=-2,
    )


@_np_or_torch
def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """Rodrigues: axis-angle → rotation matrix.

    R = I + a·[w]× + b·[w]×², a = sin θ / θ, b = (1 − cos θ) / θ², written on the unnormalised
    w = aa so no axis has to be divided out; near θ = 0 the coefficients switch to their Taylor
    series, which keeps values and gradients finite at exactly zero.

    Args:
        aa: [..., 3] axis · angle.

    Returns:
        R [..., 3, 3].
    """
    aa = _float(aa)
    theta2 = (aa * aa).sum(-1)
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    K = _skew(aa)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand(K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def _matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """R [..., 3, 3] → unit quaternion (w, x, y, z) [..., 4] with w ≥ 0.

    Shepperd's method: of the four algebraically equivalent formulas, use the one whose pivot
    (4w², 4x², 4y² or 4z²) is largest, so we never divide by a small number — this is what keeps
    the conversion accurate near θ = π, where w → 0.
    """
    m = R
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    pivots = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1
    )  # 4w², 4x², 4y², 4z²
    r = pivots.clamp_min(1e-12).sqrt()  # 2|w|, 2|x|, 2|y|, 2|z|
    d21, d02, d10 = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    s21, s02, s10 = m[..., 2, 1] + m[..., 1, 2], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 0] + m[..., 0, 1]
    # Each candidate is 4·(pivot component)·q; divide by 2·r_k to get q.
    cands = torch.stack(
        [
            torch.stack([r[..., 0] ** 2, d21, d02, d10], -1) / (2 * r[..., 0:1]),
            torch.stack([d21, r[..., 1] ** 2, s10, s02], -1) / (2 * r[..., 1:2]),
            torch.stack([d02, s10, r[..., 2] ** 2, s21], -1) / (2 * r[..., 2:3]),
            torch.stack([d10, s02, s21, r[..., 3] ** 2], -1) / (2 * r[..., 3:4]),
        ],
        dim=-2,
    )  # [..., 4 candidates, 4]
    best = pivots.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = F.normalize(q, dim=-1)
    return torch.where(q[..., :1] < 0, -q, q)


@_np_or_torch
def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix → axis-angle.

    Via the quaternion: θ = 2·atan2(|v|, w) is well conditioned everywhere, and near θ = 0 the
    factor θ/|v| tends to 2/w (its Taylor value), which we use below |v| < 1e-7.

    Args:
        R: [..., 3, 3] rotations.

    Returns:
        [..., 3] axis · angle, angle in [0, π].
    """
    q = _matrix_to_quaternion(_float(R))
    w, v = q[..., 0], q[..., 1:]
    n = v.norm(dim=-1)
    small = n < 1e-7
    n_safe = torch.where(small, torch.ones_like(n), n)
    theta = 2.0 * torch.atan2(n_safe, w)
    scale = torch.where(small, 2.0 / w.clamp_min(1e-12), theta / n_safe)
    return v * scale[..., None]


@_np_or_torch
def geodesic_distance(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Angle of R1ᵀR2: arccos(clamp((tr(R1ᵀ R2) − 1) / 2, −1, 1)).

    Args:
        R1: [..., 3, 3] rotations.
        R2: [..., 3, 3] rotations.

    Returns:
        [...] angles (radians).
    """
    dtype = torch.promote_types(_float(R1).dtype, _float(R2).dtype)
    trace = (R1.to(dtype) * R2.to(dtype)).sum(dim=(-1, -2))  # tr(AᵀB) = Σ_ij A_ij B_ij
    return torch.arccos(((trace - 1.0) / 2.0).clamp(-1.0, 1.0))


# --------------------------------------------------------------------------- projection


def _align_intrinsics(K: torch.Tensor, ndim: int) -> torch.Tensor:
    """K [*B, 4] → [*B, 1, …, 1, 4] with `ndim` dims, so K's batch dims match the *leading* dims
    of a points tensor like [*B, *N, 3] (e.g. K [B, 4] with joints [B, J, 3])."""
    missing = ndim - K.dim()
    return K.reshape(K.shape[:-1] + (1,) * missing + (4,)) if missing > 0 else K


@_np_or_torch
def project_points(points: torch.Tensor, K, z_floor: float = 0.01, near: str = "floor") -> torch.Tensor:
    """Pinhole projection, the project's only one: u = fx·x / z + cx, v = fy·y / z + cy.

    The depth rule (docs/conventions.md, "Projection"): a point at depth z ≥ `z_floor` projects
    exactly by the formula. A point nearer than that — at the camera or behind it — has no
    pixel, and dividing by its z would give inf or a pixel mirrored through the principal point,
    so it never is: `near="floor"` projects it as if at depth `z_floor` (finite, on its own side
    of the principal point: what boxes, EPE, the losses and drawing need, docs/evaluation.md),
    `near="nan"` makes its (u, v) NaN (what a table of 2D joints records).

    Args:
        points: [*B, *N, 3] camera frame.
        K: [*B, 4] (fx, fy, cx, cy), aligned on the leading dims of `points`; a plain
            (fx, fy, cx, cy) sequence or an array also serves.
        z_floor: the smallest depth divided by (m).
        near: "floor" or "nan", what a point nearer than `z_floor` becomes.

    Returns:
        uv [*B, *N, 2] with u = fx·x / max(z, z_floor) + cx ("floor") or NaN where z < z_floor ("nan").
    """
    if near not in ("floor", "nan"):
        raise ValueError(f"near must be 'floor' or 'nan', got {near!r}")
    K = torch.as_tensor(K, dtype=points.dtype, device=points.device)
    K = _align_intrinsics(K, points.dim())
    z = points[..., 2:3].clamp_min(z_floor)
    uv = points[..., 0:2] / z * K[..., 0:2] + K[..., 2:4]
    if near == "nan":
        uv = torch.where(points[..., 2:3] >= z_floor, uv, torch.full_like(uv, float("nan")))
    return uv


# --------------------------------------------------------------------------- alignment


@_np_or_torch
def procrustes_align(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Similarity-align `pred` onto `target` (the PA-MPJPE alignment of docs/evaluation.md, to the letter).

    Centre both; H = P̂cᵀ T*c = U S Vᵀ; R = V diag(1, 1, det(V Uᵀ)) Uᵀ; s = tr(R H) / tr(P̂cᵀ P̂c);
    aligned = s · P̂c Rᵀ + μ*.

    Args:
        pred: [..., J, 3] points to align.
        target: [..., J, 3] points to align onto.

    Returns:
        [..., J, 3] aligned `pred`.
    """
    dtype = torch.promote_types(_float(pred).dtype, _float(target).dtype)
    pred, target = pred.to(dtype), target.to(dtype)
    mu_p = pred.mean(-2, keepdim=True)
    mu_t = target.mean(-2, keepdim=True)
    pc, tc = pred - mu_p, target - mu_t
    H = pc.transpose(-1, -2) @ tc  # [..., 3, 3]
    U, _, Vh = torch.linalg.svd(H)
    V = Vh.transpose(-1, -2)
    # The det term flips the last singular direction when V Uᵀ would be a reflection.
    d = torch.linalg.det(V @ U.transpose(-1, -2))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    R = V @ D @ U.transpose(-1, -2)
    # A degenerate pred (all joints at one point) has zero spread: s is then irrelevant, keep it finite.
    spread = (pc * pc).sum(dim=(-1, -2)).clamp_min(torch.finfo(pred.dtype).tiny)
    s = torch.diagonal(R @ H, dim1=-2, dim2=-1).sum(-1) / spread
    return s[..., None, None] * (pc @ R.transpose(-1, -2)) + mu_t


# --------------------------------------------------------------------------- mixed projection


@_np_or_torch
def solve_inplane_translation(
    joints_rel: torch.Tensor,
    uv: torch.Tensor,
    tz: torch.Tensor,
    K: torch.Tensor,
    mask: torch.Tensor,
) -> torch.Tensor:
    """Closed-form (t^x, t^y) of the supplementary's mixed-projection head (eq. supp-mixed-proj).

    With z_j = Ẑ_j + t^z the projection u_j = f_x (X̂_j + t^x) / z_j + c_x is linear in t^x, so
    t^x = Σ_j M_j (f_x/z_j)(û_j − c_x − f_x X̂_j / z_j) / Σ_j M_j (f_x/z_j)², and the same in y.
    A sample with no unmasked joint gets (0, 0) — with finite values and gradients, because
    masked joints are replaced by harmless numbers *before* any division.

    Args:
        joints_rel: [..., J, 3] root-relative joints (X̂, Ŷ, Ẑ).
        uv: [..., J, 2] 2D anchors in *pixels* (the caller converts normalised heatmap
            coordinates with W, H).
        tz: [...] depth of the wrist.
        K: [..., 4] (fx, fy, cx, cy).
        mask: [..., J] bool or {0, 1} weights (M^dir).

    Returns:
        t_xy [..., 2].
    """
    dtype = joints_rel.dtype
    m = mask.to(dtype)
    z = joints_rel[..., 2] + tz[..., None].to(dtype)  # [..., J]
    active = m > 0
    # Masked joints may sit behind the camera (z ≤ 0): keep them out of every division.
    z_safe = torch.where(active, z, torch.ones_like(z))
    K = K.to(dtype)
    f = K[..., None, 0:2]  # [..., 1, 2] (fx, fy)
    c = K[..., None, 2:4]
    a = f / z_safe[..., None]  # [..., J, 2]  ∂u_j/∂t
    residual = uv.to(dtype) - c - a * joints_rel[..., 0:2]  # û − c − f X̂ / z
    # Masked anchors may be garbage (off-screen, even NaN): zero them rather than weight them by 0.
    residual = torch.where(active[..., None], residual, torch.zeros_like(residual))
    w = m[..., None]
    num = (w * a * residual).sum(-2)  # [..., 2]
    den = (w * a * a).sum(-2)
    solvable = den > 0
    den_safe = torch.where(solvable, den, torch.ones_like(den))
    return torch.where(solvable, num / den_safe, torch.zeros_like(num))
