"""Helpers shared by the real dataset sources: lens undistortion, safe reading of the pickled
annotation files the datasets ship, and posing their MANO parameters with our hand model.

Undistortion (DESIGN.md §3: sources yield pinhole frames). OpenCV's "rational" lens model with 8
coefficients `[k1, k2, p1, p2, k3, k4, k5, k6]` — ARCTIC's `dist8` (its `distort_pts3d_all` is this
model term by term). We undistort to the pinhole camera with the *same* K: every output pixel is
carried back through the distortion to the raw image and sampled there, so output pixel (u, v)
sees exactly the ray u = fx·x/z + cx, v = fy·y/z + cy (pixel centres at integers, no half-pixel
shift, as `cv2.remap` samples).

MANO. Datasets fit MANO with smplx or manopth, which rotate the hand about its rest wrist J0(β)
and then add `trans`, so the wrist sits at J0(β) + trans — computed with the layer the dataset
fitted with. Neither smplx (ARCTIC) nor manopth (HOI4D) applies the left-hand shapedirs fix that
our hand model applies, so by default J0(β) of the left hand comes from the file's raw shapedirs
(UNCONFIRMED whether the datasets' left betas were fitted assuming the fix: nobody says).

Pickles. ARCTIC's `.npy` dicts are object arrays (a pickle inside an .npy header) and HOI4D's hand
poses are plain pickles; both hold only dicts of numpy arrays. `np.load(allow_pickle=True)` and
`pickle.load` would run any callable a tampered file names (DESIGN.md §5), so we unpickle with an
allow-list of the numpy reconstruction functions and plain containers, and refuse the rest.
"""

from __future__ import annotations

import codecs
import copyreg
import io
import pickle
from pathlib import Path

import cv2
import numpy as np
import torch

from .base import SIDES, SourceError

# =========================================================================== lens model


def rational_distort(xy: np.ndarray, dist8: np.ndarray) -> np.ndarray:
    """Normalised undistorted image points [N, 2] (x/z, y/z) → distorted normalised points [N, 2].

    dist8 = [k1, k2, p1, p2, k3, k4, k5, k6] (OpenCV order):
      r² = x² + y²,  radial = (1 + k1 r² + k2 r⁴ + k3 r⁶) / (1 + k4 r² + k5 r⁴ + k6 r⁶)
      x' = x·radial + 2 p1 x y + p2 (r² + 2x²),  y' = y·radial + p1 (r² + 2y²) + 2 p2 x y
    """
    k1, k2, p1, p2, k3, k4, k5, k6 = (float(c) for c in np.asarray(dist8, dtype=np.float64).reshape(8))
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=1)


def undistortion_maps(K: np.ndarray, dist8: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """For each pixel of the pinhole output (same K, `width × height`), where to sample the raw
    distorted image: (map_x, map_y), each [height, width] float32, for `cv2.remap`."""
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


# =========================================================================== safe unpickling


def _numpy_globals() -> dict:
    try:  # numpy >= 2
        from numpy._core import multiarray, numeric
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core import multiarray, numeric
    table = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    for prefix in ("numpy.core", "numpy._core"):  # files written under numpy 1.x say numpy.core
        table[(f"{prefix}.multiarray", "_reconstruct")] = multiarray._reconstruct
        table[(f"{prefix}.multiarray", "scalar")] = multiarray.scalar
        table[(f"{prefix}.numeric", "_frombuffer")] = numeric._frombuffer
    return table


_ALLOWED = {
    **_numpy_globals(),
    ("_codecs", "encode"): codecs.encode,  # how Python 3 protocol-2 pickles spell bytes
    ("copy_reg", "_reconstructor"): copyreg._reconstructor,
    ("copyreg", "_reconstructor"): copyreg._reconstructor,
    ("__builtin__", "object"): object,
    ("builtins", "object"): object,
    ("collections", "OrderedDict"): dict,
}


class _NumpyOnlyUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        raise pickle.UnpicklingError(
            f"refusing to load {module}.{name}: these annotation files hold only numpy arrays, so this "
            "one is not such a file (or has been tampered with)"
        )


def _unpickle(raw: bytes, path: Path, what: str):
    try:
        return _NumpyOnlyUnpickler(io.BytesIO(raw), encoding="latin1").load()
    except Exception as exc:  # truncated, garbage, refused class
        raise SourceError(
            f"{path}: cannot read it as {what} ({type(exc).__name__}: {exc}); the file is "
            "corrupt or truncated — re-download or re-extract it"
        ) from None


def load_pickle(path: str | Path, what: str = "a pickle of numpy arrays"):
    """A pickle holding numpy arrays/dicts (e.g. an HOI4D hand pose), read with the allow-list."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SourceError(f"{path}: cannot read ({exc.strerror or exc}); check that it exists") from None
    return _unpickle(raw, path, what)


def load_npy(path: str | Path, what: str = "a NumPy .npy file"):
    """An .npy file; object arrays (np.save of a dict) are unpickled with the allow-list and a
    0-d object array is unwrapped to the object it holds (what `np.load(...).item()` gives)."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            shape, fortran, dtype = (
                np.lib.format.read_array_header_1_0(f) if version == (1, 0) else np.lib.format.read_array_header_2_0(f)
            )
            if not dtype.hasobject:
                count = int(np.prod(shape))
                data = np.fromfile(f, dtype=dtype, count=count)
                if data.size != count:
                    raise SourceError(
                        f"{path}: holds {data.size} of the {count} values its header announces "
                        "(truncated); re-download or re-extract it"
                    )
                return data.reshape(shape, order="F" if fortran else "C")
            raw = f.read()
    except SourceError:
        raise
    except FileNotFoundError:
        raise SourceError(f"{path}: missing; re-extract the dataset archive that holds it") from None
    except Exception as exc:  # not an .npy at all, or a damaged header
        raise SourceError(f"{path}: not a valid .npy file ({type(exc).__name__}: {exc}); re-download it") from None
    value = _unpickle(raw, path, what)
    if isinstance(value, np.ndarray) and value.dtype == object and value.shape == ():
        return value.item()
    return value


# =========================================================================== MANO for adapters


class DatasetHandModels:
    """Our hand models plus what adapters need from the raw MANO files: `hands_mean` per side
    and the rest-wrist regressor J0(β) = j0 + D·β of the layer the dataset fitted with."""

    def __init__(
        self,
        folder: str | Path,
        wrist_without_left_fix: bool = True,
        need_hands_mean: bool = False,
        dataset: str = "this dataset",
    ):
        from vidihand.hand_model import MANO_FILES, HandModelError, load_hand_models, load_mano_pickle

        folder = Path(folder)
        try:
            self.models = load_hand_models(folder)
            raw = {side: load_mano_pickle(folder / MANO_FILES[side]) for side in SIDES}
        except HandModelError as exc:
            raise SourceError(str(exc)) from None
        self.hands_mean, self._j0, self._j0_dirs = {}, {}, {}
        for side in SIDES:
            if need_hands_mean and "hands_mean" not in raw[side]:
                raise SourceError(
                    f"{folder / MANO_FILES[side]}: no 'hands_mean'; {dataset} stores poses relative "
                    "to it (flat_hand_mean=False), so the official MANO file is needed"
                )
            self.hands_mean[side] = np.asarray(raw[side].get("hands_mean", np.zeros(45)), np.float64).reshape(45)
            shapedirs = raw[side]["shapedirs"]
            if side == "left" and not wrist_without_left_fix:
                shapedirs = self.models["left"].shapedirs.numpy()
            row = np.asarray(raw[side]["J_regressor"], np.float64)[0]
            self._j0[side] = row @ np.asarray(raw[side]["v_template"], np.float64)  # [3]
            self._j0_dirs[side] = np.einsum("v,vcs->cs", row, np.asarray(shapedirs, np.float64))  # [3, 10]

    def rest_wrist(self, side: str, betas: np.ndarray) -> np.ndarray:
        """Rest-pose wrist joint J0(β) [N, 3] for betas [N, 10]."""
        return self._j0[side] + betas @ self._j0_dirs[side].T

    def pose(
        self, side: str, global_orient: np.ndarray, hand_pose: np.ndarray, betas: np.ndarray, wrist: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame joints [N, 21, 3] and vertices [N, 778, 3]: our model's root-relative output
        for (global_orient [N,3,3], hand_pose [N,15,3,3], betas [N,10]) placed at `wrist` [N, 3]."""
        previous = torch.get_num_threads()
        torch.set_num_threads(1)  # a Ray worker owns one CPU; intra-op threads only oversubscribe it
        try:
            with torch.no_grad():
                out = self.models[side](
                    torch.from_numpy(np.ascontiguousarray(global_orient, np.float64)),
                    torch.from_numpy(np.ascontiguousarray(hand_pose, np.float64)),
                    torch.from_numpy(np.ascontiguousarray(betas, np.float64)),
                )
        finally:
            torch.set_num_threads(previous)
        return out.joints.numpy() + wrist[:, None], out.vertices.numpy() + wrist[:, None]


# =========================================================================== checking by eye

# OpenPose hand bones (parent, child), for drawing.
HAND_BONES = tuple((0 if j % 4 == 1 else j - 1, j) for j in range(1, 21))
SIDE_COLORS = {"left": (60, 120, 255), "right": (255, 80, 60)}  # RGB


def project(points: np.ndarray, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """[N, 3] camera points → [N, 2] pixels, u = fx·x/z + cx (DESIGN.md §3); z clamped at 1 cm."""
    z = np.maximum(points[:, 2], 0.01)
    return np.stack([fx * points[:, 0] / z + cx, fy * points[:, 1] / z + cy], axis=1)


def draw_hands(frame: np.ndarray, hands, K) -> np.ndarray:
    """A copy of the RGB `frame` with each annotation's projected joints and bones drawn on it.
    `hands`: HandAnnotation-like objects (side, joints3d [21,3]); K = (fx, fy, cx, cy)."""
    out = np.ascontiguousarray(frame).copy()
    thickness = max(1, round(out.shape[0] / 400))
    for hand in hands:
        uv = project(np.asarray(hand.joints3d, np.float64), *K)
        color = SIDE_COLORS[hand.side]
        for a, b in HAND_BONES:
            pa, pb = uv[a], uv[b]
            if np.all(np.abs(np.concatenate([pa, pb])) < 1e5):
                cv2.line(
                    out,
                    tuple(int(round(c)) for c in pa),
                    tuple(int(round(c)) for c in pb),
                    color,
                    thickness,
                    cv2.LINE_AA,
                )
        for j, (u, v) in enumerate(uv):
            if abs(u) < 1e5 and abs(v) < 1e5:
                cv2.circle(
                    out, (int(round(u)), int(round(v))), thickness * (3 if j == 0 else 2), color, -1, cv2.LINE_AA
                )
    return out


def save_montage(frames: list[np.ndarray], path: str | Path, max_width: int = 2400) -> Path:
    """RGB frames side by side, scaled to at most `max_width` pixels, written as an image file."""
    row = np.concatenate(frames, axis=1)
    if row.shape[1] > max_width:
        scale = max_width / row.shape[1]
        row = cv2.resize(row, (max_width, max(1, round(row.shape[0] * scale))), interpolation=cv2.INTER_AREA)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(row, cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: OpenCV could not write the image (unknown extension?)")
    return path
