"""A vectorised z-buffered triangle rasterizer (numpy, no OpenGL), Lambert shading, and the hand
overlays the VACE fine-tune learns to draw (`vidihand.conventions.OVERLAY_KINDS`): a
semi-transparent shaded mesh or a skeleton, alpha-blended on top of the frame *everywhere* the
hand projects — also where the scene occludes it — in fixed, distinct left/right colours.

Pixel convention: pixel (row i, column j) covers [j, j+1) × [i, i+1) in the continuous image
coordinates of `project_points` (u = fx·x/z + cx, no half-pixel shift), so it is sampled at its
centre (j + 0.5, i + 0.5) — the same bounds, [0, W) × [0, H), that the evaluator uses.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from vidihand.conventions import HAND_BONES, NUM_JOINTS
from vidihand.hands.geometry import project_points

LEFT_COLOR = (60, 140, 255)  # RGB, mesh overlay of the left hand
RIGHT_COLOR = (255, 120, 50)  # and of the right hand
SIDE_COLORS = {"left": LEFT_COLOR, "right": RIGHT_COLOR}
# Skeleton overlays: one colour per finger (thumb, index, middle, ring, pinky), two disjoint
# palettes so that left and right stay distinguishable even finger by finger.
FINGER_COLORS = {
    "left": ((0, 200, 255), (40, 110, 255), (40, 220, 130), (150, 240, 40), (20, 255, 220)),
    "right": ((255, 60, 60), (255, 150, 30), (255, 225, 40), (255, 90, 190), (190, 80, 255)),
}

_FACE_BITS = 22  # face index bits inside the packed z-buffer key (≤ 4M faces per raster)
_DEPTH_LEVELS = float(2**40)  # quantisation of 1/z for the z-test (exact depth is recomputed)


@dataclass
class Raster:
    """What each covered pixel sees, stored compactly (only covered pixels, ascending order).

    pixels [N] flat index row·width + col; face [N] int64 index of the visible face; depth [N]
    its camera z (m); bary [N, 3] perspective-correct barycentrics of that face at the pixel.
    """

    height: int
    width: int
    pixels: np.ndarray
    face: np.ndarray
    depth: np.ndarray
    bary: np.ndarray

    def mask(self) -> np.ndarray:
        """[H, W] bool, True where some face is visible."""
        out = np.zeros(self.height * self.width, dtype=bool)
        out[self.pixels] = True
        return out.reshape(self.height, self.width)

    def face_image(self) -> np.ndarray:
        """[H, W] int64 face index, −1 where nothing is visible."""
        out = np.full(self.height * self.width, -1, dtype=np.int64)
        out[self.pixels] = self.face
        return out.reshape(self.height, self.width)

    def depth_image(self) -> np.ndarray:
        """[H, W] float64 depth, inf where nothing is visible."""
        out = np.full(self.height * self.width, np.inf)
        out[self.pixels] = self.depth
        return out.reshape(self.height, self.width)


def _intrinsics(K) -> tuple[float, float, float, float]:
    fx, fy, cx, cy = (float(k) for k in np.asarray(K, dtype=np.float64).reshape(4))
    return fx, fy, cx, cy


def _empty(H: int, W: int) -> Raster:
    return Raster(H, W, np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3)))


def rasterize(
    vertices: np.ndarray, faces: np.ndarray, K, height: int, width: int, near: float = 0.01, cull_back: bool = False
) -> Raster:
    """Z-buffer rasterization of a triangle mesh given in the camera frame.

    Faces with a vertex closer than `near` are dropped (no near-plane clipping: hands and props
    live far in front of the camera). Vectorised over faces *and* pixels: each face is cut into
    pixel rows, each row's covered span is solved in closed form, and all spans are expanded
    into one flat pixel array.

    Args:
        vertices: [V, 3] meters, OpenCV camera frame.
        faces: [F, 3] int vertex indices.
        K: (fx, fy, cx, cy).
        height: image rows.
        width: image columns.
        near: smallest vertex depth (m) of a drawn face.
        cull_back: drop faces whose (counter-clockwise, right-handed) normal points away from
            the camera — about half the work for a closed, outward-oriented mesh; otherwise
            both windings are drawn.

    Returns:
        The `Raster` of the visible faces.
    """
    fx, fy, cx, cy = _intrinsics(K)
    v = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    H, W = int(height), int(width)
    if len(faces) >= 2**_FACE_BITS:
        raise ValueError(f"rasterize takes at most {2**_FACE_BITS - 1} faces, got {len(faces)}")
    if len(faces) == 0:
        return _empty(H, W)

    # 1. Project (depth floored at `near`); shift by −0.5 so that integer coordinates are pixel centres.
    z = v[:, 2]
    uv = project_points(v, (fx, fy, cx, cy), z_floor=near) - 0.5
    px, py = uv[:, 0], uv[:, 1]
    tz, tx, ty = z[faces], px[faces], py[faces]  # [F, 3]

    # 2. Per face, barycentrics and 1/z as affine functions of the pixel: w_k = a_k x + b_k y + c_k
    #    (1/z is affine in screen space, which makes the depth test perspective-correct).
    area = (tx[:, 1] - tx[:, 0]) * (ty[:, 2] - ty[:, 0]) - (tx[:, 2] - tx[:, 0]) * (ty[:, 1] - ty[:, 0])
    lo_y = np.maximum(np.ceil(ty.min(1)), 0)
    hi_y = np.minimum(np.floor(ty.max(1)), H - 1)
    # In these image axes (y down) a face whose normal points towards the camera has area < 0.
    keep = (tz > near).all(1) & ((area < -1e-12) if cull_back else (np.abs(area) > 1e-12)) & (hi_y >= lo_y)
    keep &= (tx.max(1) >= 0) & (tx.min(1) <= W - 1)
    idx = np.flatnonzero(keep)
    if len(idx) == 0:
        return _empty(H, W)
    xs, ys, inv_area = tx[idx], ty[idx], 1.0 / area[idx]
    nxt, prv = [1, 2, 0], [2, 0, 1]  # the edge opposite vertex k runs from vertex k+1 to k+2
    a = (ys[:, nxt] - ys[:, prv]) * inv_area[:, None]  # [F', 3]
    b = (xs[:, prv] - xs[:, nxt]) * inv_area[:, None]
    c = (xs[:, nxt] * ys[:, prv] - xs[:, prv] * ys[:, nxt]) * inv_area[:, None]
    iz = 1.0 / tz[idx]
    # One row of coefficients per face, so that later stages gather once: [F', 12] =
    # (a0..a2, a_z, b0..b2, b_z, c0..c2, c_z) with 1/z = a_z x + b_z y + c_z.
    coef = np.concatenate(
        [a, (a * iz).sum(1, keepdims=True), b, (b * iz).sum(1, keepdims=True), c, (c * iz).sum(1, keepdims=True)], 1
    )

    # 3. Rows: one entry per (face, pixel row) the face spans.
    rows_per_face = (hi_y[idx] - lo_y[idx] + 1).astype(np.int64)
    row_face = np.repeat(np.arange(len(idx)), rows_per_face)
    first_row = np.cumsum(rows_per_face) - rows_per_face
    row_y = np.repeat(lo_y[idx] - first_row, rows_per_face) + np.arange(len(row_face))
    rc = np.repeat(coef, rows_per_face, axis=0)
    # On row y, w_k ≥ 0 ⇔ a_k x ≥ −(b_k y + c_k): a lower bound on x where a_k > 0, an upper one
    # where a_k < 0, and all-or-nothing where a_k = 0. A tolerance makes spans of neighbouring
    # faces overlap on their shared edge instead of leaving one-pixel cracks.
    ra, rest = rc[:, 0:3], rc[:, 4:7] * row_y[:, None] + rc[:, 8:11]  # [R, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        bound = -rest / ra
    x_lo = np.max(bound, axis=1, where=ra > 0, initial=-np.inf)
    x_hi = np.min(bound, axis=1, where=ra < 0, initial=np.inf)
    flat_ok = ((ra != 0) | (rest >= -1e-9)).all(1)
    x_lo = np.maximum(np.ceil(x_lo - 1e-7), 0)
    x_hi = np.minimum(np.floor(x_hi + 1e-7), W - 1)
    span = np.where(flat_ok, x_hi - x_lo + 1, 0).clip(0).astype(np.int64)
    live = span > 0
    row_face, row_y, x_lo, span, rc = row_face[live], row_y[live], x_lo[live], span[live], rc[live]

    # 4. Pixels: expand every span.
    start = np.cumsum(span) - span
    dx = np.arange(int(span.sum())) - np.repeat(start, span)
    inv_row = rc[:, 3] * x_lo + rc[:, 7] * row_y + rc[:, 11]  # 1/z at each span's first pixel
    inv_z = np.repeat(inv_row, span) + np.repeat(rc[:, 3], span) * dx
    pix = np.repeat(row_y.astype(np.int64) * W + x_lo.astype(np.int64), span) + dx
    owner = np.repeat(row_face, span)

    # 5. Z-test: the nearest face has the largest 1/z; pack (1/z, face) into one int64, take max.
    level = np.clip(inv_z * (_DEPTH_LEVELS * near), 0, _DEPTH_LEVELS - 1).astype(np.int64)
    if len(pix) == 0:
        return _empty(H, W)
    first = int(pix.min())  # a z-buffer over the covered pixel range only
    zbuf = np.full(int(pix.max()) - first + 1, -1, dtype=np.int64)
    np.maximum.at(zbuf, pix - first, (level << _FACE_BITS) | owner)
    hit = np.flatnonzero(zbuf >= 0)
    winner = zbuf[hit] & ((1 << _FACE_BITS) - 1)
    hit += first

    # 6. Exact depth and perspective-correct barycentrics at the winning faces.
    hy, hx = np.divmod(hit, W)
    # [x, y, 1] times the face's 3×4 coefficient block: barycentrics (3) and 1/z (1) in one go.
    hc = coef[winner].reshape(-1, 3, 4)
    xy1 = np.ones((len(hit), 3))
    xy1[:, 0], xy1[:, 1] = hx, hy
    w4 = np.einsum("nr,nrc->nc", xy1, hc)
    w, inv = w4[:, :3], w4[:, 3]
    return Raster(H, W, hit, idx[winner], 1.0 / inv, w * iz[winner] / inv[:, None])


def outward_faces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """`faces` wound so that normals point out of the (nearly closed) mesh, by the sign of the enclosed volume.

    A mirrored (left) hand that reuses the right hand's faces gets them flipped.

    Args:
        vertices: [V, 3] mesh.
        faces: [F, 3] int vertex indices.

    Returns:
        [F, 3] `faces`, or `faces` with two corners swapped.
    """
    v = vertices - vertices.mean(0)
    volume = np.einsum("ij,ij->", v[faces[:, 0]], np.cross(v[faces[:, 1]], v[faces[:, 2]]))
    return faces if volume >= 0 else faces[:, [0, 2, 1]]


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals: vertices [V, 3], faces [F, 3] → [V, 3]."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2·area
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def lambert(
    raster: Raster,
    normals: np.ndarray,
    faces: np.ndarray,
    light_dir=(0.0, 0.0, -1.0),
    ambient: float = 0.35,
    diffuse: float = 0.65,
) -> np.ndarray:
    """Lambert intensity of each covered pixel of `raster`: ambient + diffuse·|n·l|.

    Gouraud: n·l is evaluated at the vertices and interpolated with the perspective-correct
    barycentrics (the dot with the interpolated normal, not renormalised — invisible on a
    smooth mesh like MANO, and a fraction of the per-pixel work). Give hard-edged meshes one
    vertex per face corner so that their vertex normals are the face normals.
    Two-sided (|n·l|): mirrored (left) meshes and open edges light the same way.

    Args:
        raster: the rasterized mesh.
        normals: [V, 3] unit vertex normals.
        faces: [F, 3] the faces `raster` was drawn from.
        light_dir: [3] from the surface towards the light (camera frame; the default is a headlight).
        ambient: intensity everywhere.
        diffuse: intensity added at |n·l| = 1.

    Returns:
        [N] intensity per covered pixel, in the order of `raster.pixels`.
    """
    light = np.asarray(light_dir, dtype=np.float64)
    corner_dots = (normals @ (light / np.linalg.norm(light)))[np.asarray(faces, dtype=np.int64)]  # [F, 3]
    cos = np.einsum("nk,nk->n", raster.bary, corner_dots[raster.face])
    return ambient + diffuse * np.abs(cos)


def _blend(frame: np.ndarray, color: np.ndarray, pixels: np.ndarray, alpha: float) -> np.ndarray:
    """frame with `color` [N, 3] alpha-blended at flat pixel indices `pixels` [N]."""
    out = frame.copy()
    flat = out.reshape(-1, 3)
    base = flat[pixels].astype(np.float32)
    flat[pixels] = np.clip((1 - alpha) * base + alpha * color + 0.5, 0, 255).astype(np.uint8)
    return out


def _check_frame(frame: np.ndarray) -> np.ndarray:
    frame = np.asarray(frame)
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"frame must be uint8 [H, W, 3], got {frame.dtype} {frame.shape}")
    return frame


def draw_mesh_overlay(
    frame: np.ndarray,
    meshes: Sequence[tuple[str, np.ndarray]],
    faces: np.ndarray | Mapping[str, np.ndarray],
    K,
    alpha: float = 0.6,
) -> np.ndarray:
    """Alpha-blend shaded hand meshes over `frame`; returns a new frame.

    The hands are z-tested against each other only, never against the scene, so the overlay is
    drawn where the hand is occluded too.

    Args:
        frame: [H, W, 3] uint8.
        meshes: [(side, vertices_cam [778, 3]), …].
        faces: one [F, 3] array for all, or {side: [F, 3]}.
        K: (fx, fy, cx, cy).
        alpha: opacity of the overlay.

    Returns:
        [H, W, 3] uint8.
    """
    frame = _check_frame(frame)
    if not meshes:
        return frame.copy()
    all_v, all_f, colors, offset = [], [], [], 0
    for side, verts in meshes:
        verts = np.asarray(verts, dtype=np.float64)
        f = np.asarray(faces[side] if isinstance(faces, Mapping) else faces, dtype=np.int64)
        f = outward_faces(verts, f)
        all_v.append(verts)
        all_f.append(f + offset)
        colors.append(np.broadcast_to(np.asarray(SIDE_COLORS[side], np.float32), (len(f), 3)))
        offset += len(verts)
    v, f = np.concatenate(all_v), np.concatenate(all_f)
    # Hands are closed but for the wrist opening, so culling back faces only opens that hole
    # (and halves the work); the faces were oriented outwards above.
    raster = rasterize(v, f, K, frame.shape[0], frame.shape[1], cull_back=True)
    shade = lambert(raster, vertex_normals(v, f), f)
    color = np.concatenate(colors)[raster.face] * shade[:, None]
    return _blend(frame, color, raster.pixels, alpha)


def clip_to_near(p: np.ndarray, q: np.ndarray, near: float):
    """Clip the 3D segment p–q to z ≥ near; None when it lies wholly behind."""
    if p[2] < near and q[2] < near:
        return None
    if p[2] < near:
        p = p + (q - p) * (near - p[2]) / (q[2] - p[2])
    elif q[2] < near:
        q = q + (p - q) * (near - q[2]) / (p[2] - q[2])
    return p, q


def draw_skeleton_overlay(
    frame: np.ndarray, skeletons: Sequence[tuple[str, np.ndarray]], K, alpha: float = 0.6, near: float = 0.01
) -> np.ndarray:
    """Alpha-blend hand skeletons (bones + joints, one colour per finger) over `frame`.

    Bones are drawn far to near so a nearer finger covers a farther one; line width scales with
    the image (3 px at 480 rows).

    Args:
        frame: [H, W, 3] uint8.
        skeletons: [(side, joints_cam [21, 3] OpenPose order), …].
        K: (fx, fy, cx, cy).
        alpha: opacity of the overlay.
        near: bones are clipped to depths ≥ `near` (m); joints nearer are not drawn.

    Returns:
        [H, W, 3] uint8.
    """
    frame = _check_frame(frame)
    H, W = frame.shape[:2]
    fx, fy, cx, cy = _intrinsics(K)
    thickness = max(1, int(round(min(H, W) / 160)))
    radius = thickness + 1
    shift = 4  # cv2 sub-pixel precision: coordinates in 1/16 px
    layer = np.zeros_like(frame)
    mask = np.zeros((H, W), dtype=np.uint8)

    points, items = [], []  # camera-frame points to draw; (depth, kind, point indices, colour)
    for side, joints in skeletons:
        j = np.asarray(joints, dtype=np.float64).reshape(NUM_JOINTS, 3)
        for bone_idx, (a, b) in enumerate(HAND_BONES):  # finger by finger: bone i belongs to finger i // 4
            seg = clip_to_near(j[a], j[b], near)
            if seg is not None:
                depth = 0.5 * (seg[0][2] + seg[1][2])
                items.append((depth, "bone", (len(points), len(points) + 1), FINGER_COLORS[side][bone_idx // 4]))
                points += seg
        for k in range(NUM_JOINTS):
            if j[k, 2] >= near:
                color = SIDE_COLORS[side] if k == 0 else FINGER_COLORS[side][(k - 1) // 4]
                items.append((j[k, 2], "joint", (len(points),), color))
                points.append(j[k])
    # Every point is at depth ≥ near (bones clipped, nearer joints dropped), so the floor is only a
    # guard; −0.5 and the fixed point turn continuous coordinates into cv2's integer-centred ones.
    uv = project_points(np.asarray(points, np.float64).reshape(-1, 3), (fx, fy, cx, cy), z_floor=near) - 0.5
    px = [(int(round(u)), int(round(v))) for u, v in np.clip(uv, -1e6, 1e6) * (1 << shift)]
    # Far first; at equal depth bones before joints so the joint dots stay visible.
    items.sort(key=lambda it: (-it[0], it[1] == "joint"))
    for _, kind, at, color in items:
        if kind == "bone":
            cv2.line(layer, px[at[0]], px[at[1]], color, thickness, cv2.LINE_8, shift)
            cv2.line(mask, px[at[0]], px[at[1]], 255, thickness, cv2.LINE_8, shift)
        else:
            cv2.circle(layer, px[at[0]], radius << shift, color, -1, cv2.LINE_8, shift)
            cv2.circle(mask, px[at[0]], radius << shift, 255, -1, cv2.LINE_8, shift)
    pixels = np.flatnonzero(mask)
    return _blend(frame, layer.reshape(-1, 3)[pixels].astype(np.float32), pixels, alpha)


def overlay_targets(
    frames: np.ndarray,
    hands: Sequence[tuple[int, str, np.ndarray, np.ndarray | None]],
    K,
    width: int,
    height: int,
    kinds: Sequence[str],
    faces: np.ndarray | Mapping[str, np.ndarray] | None = None,
    alpha: float = 0.6,
) -> dict[str, np.ndarray]:
    """The overlay targets of one segment (the `render` stage's, and `encode`'s when it renders in memory).

    Args:
        frames: [T, H_pad, W_pad, 3] uint8; overlays are drawn on the unpadded `[:height, :width]`
            image, the padding stays as it is.
        hands: [(frame, side, joints_cam [21, 3], vertices_cam [778, 3] or None), …].
        kinds: the wanted kinds among `skeleton`, `mesh`. A mesh target is drawn only when every
            hand of the segment has vertices: one with some hands missing would teach the model
            to drop them.
        faces: one [F, 3] array or {side: [F, 3]} (needed for `mesh`).

    Returns:
        {kind: [T, H_pad, W_pad, 3] uint8} for the kinds drawn.
    """
    has_mesh = all(v is not None and np.isfinite(v).all() for _, _, _, v in hands)
    kinds = [k for k in kinds if k == "skeleton" or (k == "mesh" and has_mesh)]
    out = {kind: np.array(frames, copy=True) for kind in kinds}
    by_frame: dict[int, list] = {}
    for hand in hands:
        by_frame.setdefault(int(hand[0]), []).append(hand)
    for t, rows in sorted(by_frame.items()):
        view = frames[t, :height, :width]
        if "skeleton" in out:
            out["skeleton"][t, :height, :width] = draw_skeleton_overlay(
                view, [(side, joints) for _, side, joints, _ in rows], K, alpha=alpha
            )
        if "mesh" in out:
            out["mesh"][t, :height, :width] = draw_mesh_overlay(
                view, [(side, verts) for _, side, _, verts in rows], faces, K, alpha=alpha
            )
    return out
