"""Procedural egocentric clips with exact MANO ground truth: the embedded default dataset.

Each sequence is a pure function of (seed, sequence index): a panning textured background, 0, 1
or 2 hands of the MANO layer with smooth articulated motion at 0.3–0.8 m, some entering or
leaving the frame, boxes passing between the camera and the hands, and slowly changing light.
Everything is rendered by `vidihand.hands.render.rasterize`, on the fly, so nothing is stored and the
same seed gives the same bytes. Ground truth covers every hand in every frame, also when it is
occluded or off screen. The camera moves through a world frame (`read_camera_poses`: a smooth head
motion, drawn from its own seeded stream so that frames and hands do not depend on it); the hands
are generated in the camera frame, so their world-frame joints are those poses applied to them.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch

from vidihand.conventions import SIDES
from vidihand.hands.geometry import axis_angle_to_matrix
from vidihand.hands.mano import HandModel, load_hand_models
from vidihand.hands.render import lambert, rasterize, vertex_normals
from vidihand.sources.base import HandAnnotation, Intrinsics, SequenceInfo, Source, SourceError

LABEL_BACKGROUND, LABEL_LEFT, LABEL_RIGHT, LABEL_OCCLUDER = 0, 1, 2, 3
_NAME = re.compile(r"^seq_(\d{4,})$")
# Template axes of the synthetic MANO right hand: fingers +x, back of the hand +y, thumb −z.
# Egocentric base pose: fingers pointing up the image and away from the camera, back of the hand
# facing the camera (columns = camera-frame images of the template axes).
_C, _S = np.cos(np.radians(25)), np.sin(np.radians(25))  # the hand leans 25° away from the image plane
_BASE_ORIENT = {
    "right": np.array([[0.0, -_C, _S], [0.0, -_S, -_C], [1.0, 0.0, 0.0]]).T,
    "left": np.array([[0.0, _C, -_S], [0.0, -_S, -_C], [-1.0, 0.0, 0.0]]).T,
}
# A unit cube with one vertex per face corner, so it shades flat (hard edges), outward-wound.
_CORNERS = np.array([[x, y, z] for z in (-1, 1) for (x, y) in ((-1, -1), (1, -1), (1, 1), (-1, 1))], float)
_QUADS = ((0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7))
_CUBE = np.concatenate([_CORNERS[list(q)] for q in _QUADS])  # [24, 3]
_CUBE_FACES = np.array([[4 * i + j for j in tri] for i in range(6) for tri in ((0, 1, 2), (0, 2, 3))])


@contextmanager
def _single_torch_thread():
    """A batch of a few dozen hands is too small for intra-op threads: they only add
    synchronisation, which costs 10x on a busy machine (Ray workers share their cores)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _smooth(rng, T, fps, lo, hi, size=()):
    """Smooth random signal(s) [T, *size] in [lo, hi]: two sinusoids of 0.1–0.8 Hz."""
    t = np.arange(T)[:, None] / fps
    n = int(np.prod(size)) if size else 1
    out = np.zeros((T, n))
    for _ in range(2):
        f = rng.uniform(0.1, 0.8, n)
        out += np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi, n))
    out = 0.5 + 0.25 * out  # in [0, 1]
    return (lo + (hi - lo) * out).reshape((T,) + tuple(size))


@dataclass
class _Hand:
    side: str
    global_orient: np.ndarray  # [T, 3, 3]
    hand_pose: np.ndarray  # [T, 15, 3, 3]
    betas: np.ndarray  # [10]
    transl: np.ndarray  # [T, 3] wrist, camera frame
    skin: np.ndarray  # [3] RGB 0..1
    vertices: np.ndarray | None = None  # [T, 778, 3] camera frame
    joints: np.ndarray | None = None  # [T, 21, 3]


@dataclass
class _Plan:
    hands: list
    occluders: list  # (centers [T,3], half sizes [3], rotations [T,3,3], colour [3])
    background: np.ndarray  # [Hb, Wb, 3] float32 0..1
    pan: np.ndarray  # [T, 2] int offsets (row, col) into the background
    light_dir: np.ndarray  # [T, 3] from the scene towards the light (camera frame)
    gain: np.ndarray  # [T] overall brightness


def _hand_pose_track(rng, side, T, fps):
    """[T, 15, 3] axis-angle: finger curls about the template's flexion axis, spread, thumb wobble."""
    flex_axis = np.array([0.0, 0.0, -1.0]) if side == "right" else np.array([0.0, 0.0, 1.0])
    spread_axis = np.array([0.0, 1.0, 0.0]) if side == "right" else np.array([0.0, -1.0, 0.0])
    aa = np.zeros((T, 15, 3))
    grip = _smooth(rng, T, fps, 0.0, 1.0)[:, None]  # a shared open/close rhythm
    for finger in range(4):  # MANO joint blocks: index 0-2, middle 3-5, pinky 6-8, ring 9-11
        own = _smooth(rng, T, fps, 0.0, 0.5, (3,))
        curl = 1.1 * grip * rng.uniform(0.5, 1.0) + own
        aa[:, 3 * finger : 3 * finger + 3] = curl[..., None] * flex_axis
        aa[:, 3 * finger] += _smooth(rng, T, fps, -0.15, 0.15)[:, None] * spread_axis
    aa[:, 12:15] = _smooth(rng, T, fps, -0.35, 0.35, (3, 3))
    aa[:, 12:15] += (0.5 * grip[..., None]) * flex_axis
    return aa


class SyntheticSource(Source):
    """The embedded default dataset, deterministic in `seed`."""

    dataset = "synthetic"

    def __init__(
        self,
        hand_model_path,
        num_sequences: int = 24,
        frames_per_sequence: int = 34,
        width: int = 160,
        height: int = 128,
        fps: float = 30.0,
        seed: int = 0,
        test_fraction: float = 0.25,
        focal_scale: float = 0.75,
        hand_count_probs: tuple = (0.1, 0.3, 0.6),
        occluder_prob: float = 0.5,
        enter_leave_prob: float = 0.4,
    ):
        if num_sequences < 1 or frames_per_sequence < 1 or width < 8 or height < 8:
            raise ValueError("SyntheticSource needs ≥ 1 sequence, ≥ 1 frame and at least 8×8 pixels")
        if not 0.0 <= test_fraction <= 1.0:
            raise ValueError(f"test_fraction must lie in [0, 1], got {test_fraction}")
        self.hand_model_path = str(hand_model_path)
        self.num_sequences, self.frames_per_sequence = int(num_sequences), int(frames_per_sequence)
        self.width, self.height, self.fps, self.seed = int(width), int(height), float(fps), int(seed)
        self.test_fraction, self.focal_scale = float(test_fraction), float(focal_scale)
        self.hand_count_probs = tuple(float(p) for p in hand_count_probs)
        self.occluder_prob, self.enter_leave_prob = float(occluder_prob), float(enter_leave_prob)
        self._models = None

    def __getstate__(self):  # models are reloaded where the source lands (a Ray worker)
        state = dict(self.__dict__)
        state["_models"] = None
        state.pop("_plan_cache", None)
        return state

    # ------------------------------------------------------------------ Source contract

    def sequences(self) -> list[SequenceInfo]:
        n_test = int(round(self.test_fraction * self.num_sequences))
        test = set(np.random.default_rng([self.seed, 0x5E]).permutation(self.num_sequences)[:n_test].tolist())
        return [
            SequenceInfo(
                self.dataset,
                f"seq_{i:04d}",
                "test" if i in test else "train",
                self.frames_per_sequence,
                self.width,
                self.height,
                self.fps,
                extra={"index": i},
            )
            for i in range(self.num_sequences)
        ]

    def intrinsics(self, info: SequenceInfo) -> Intrinsics:
        f = self.focal_scale * self.width
        return Intrinsics(f, f, self.width / 2.0, self.height / 2.0)

    def read_frames(self, info: SequenceInfo, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        plan = self._plan(self._index(info))
        stop = self.frames_per_sequence if stop is None else min(stop, self.frames_per_sequence)
        for t in range(start, stop):
            yield self._render(plan, t)[0]

    def read_hands(self, info: SequenceInfo) -> list[HandAnnotation]:
        plan = self._plan(self._index(info))
        out = []
        for t in range(self.frames_per_sequence):
            for hand in plan.hands:
                out.append(
                    HandAnnotation(
                        frame=t,
                        side=hand.side,
                        joints3d=hand.joints[t].copy(),
                        vertices=hand.vertices[t].copy(),
                        global_orient=hand.global_orient[t].copy(),
                        hand_pose=hand.hand_pose[t].copy(),
                        betas=hand.betas.copy(),
                    )
                )
        return out

    def read_camera_poses(self, info: SequenceInfo) -> np.ndarray:
        """[T, 4, 4] camera-to-world: a head about 1.5 m above a world origin 0.4 m away, turning by
        up to ±0.3 rad about each axis and moving by up to ±0.15 m, smoothly (0.1–0.8 Hz), as a pure
        function of (seed, sequence index) on a stream of its own (`_camera_trajectory`)."""
        rng = np.random.default_rng([self.seed, self._index(info), 0xCA])
        return _camera_trajectory(rng, self.frames_per_sequence, self.fps)

    def render_frame(self, info: SequenceInfo, t: int):
        """(frame [H, W, 3] uint8, labels [H, W] uint8 LABEL_*, depth [H, W] float64) of frame t."""
        return self._render(self._plan(self._index(info)), t)

    # ------------------------------------------------------------------ scene generation

    def _index(self, info: SequenceInfo) -> int:
        index = info.extra.get("index") if info.extra else None
        if index is None:
            m = _NAME.match(info.sequence)
            if not m:
                raise SourceError(
                    f"synthetic sequence {info.sequence!r}: not a name this source made "
                    "(expected seq_NNNN); list sequences with SyntheticSource.sequences()"
                )
            index = int(m.group(1))
        if not 0 <= index < self.num_sequences:
            raise SourceError(f"synthetic sequence {info.sequence!r}: index {index} outside 0…{self.num_sequences - 1}")
        return int(index)

    def models(self) -> dict[str, HandModel]:
        if self._models is None:
            self._models = load_hand_models(self.hand_model_path)
        return self._models

    def _plan(self, index: int) -> _Plan:
        return _cached_plan(self, index)

    def _make_plan(self, index: int) -> _Plan:
        rng = np.random.default_rng([self.seed, index])
        T, fps = self.frames_per_sequence, self.fps
        K = self.intrinsics(None)
        n_hands = rng.choice(3, p=np.asarray(self.hand_count_probs) / sum(self.hand_count_probs))
        sides = list(SIDES) if n_hands == 2 else [str(rng.choice(list(SIDES)))] * int(n_hands)
        hands = [self._make_hand(rng, side, T, fps, K) for side in sides]
        self._pose_hands(hands)
        occluders = []
        if hands and rng.random() < self.occluder_prob:
            for _ in range(int(rng.integers(1, 3))):
                target = hands[int(rng.integers(len(hands)))]
                occluders.append(self._make_occluder(rng, target, T, K))
        margin = max(self.height, self.width) // 4
        background = _texture(rng, self.height + 2 * margin, self.width + 2 * margin)
        pan = np.stack([_smooth(rng, T, fps, 0, 2 * margin), _smooth(rng, T, fps, 0, 2 * margin)], 1)
        light = np.stack([_smooth(rng, T, fps, -0.6, 0.6), _smooth(rng, T, fps, -0.6, 0.6), -np.ones(T)], 1)
        gain = _smooth(rng, T, fps, 0.6, 1.2)
        return _Plan(hands, occluders, background, np.round(pan).astype(int), light, gain)

    def _make_hand(self, rng, side, T, fps, K) -> _Hand:
        z = _smooth(rng, T, fps, *sorted(rng.uniform(0.3, 0.8, 2)))
        # Image-plane position, as a fraction of the half-width: left hand on the left, right on the right.
        sign = -1.0 if side == "left" else 1.0
        u = sign * _smooth(rng, T, fps, 0.1, 0.7)
        v = _smooth(rng, T, fps, 0.0, 0.8)
        if rng.random() < self.enter_leave_prob:  # slide in from / out through the bottom or side
            ramp = np.clip(np.linspace(1.5, -0.5, T) if rng.random() < 0.5 else np.linspace(-0.5, 1.5, T), 0, None)
            v = v + 1.8 * ramp * rng.uniform(0.6, 1.0)
            u = u + sign * ramp * rng.uniform(0.0, 1.0)
        transl = np.stack([u * (K.cx / K.fx) * z, v * (K.cy / K.fy) * z, z], 1)
        wobble = _smooth(rng, T, fps, -0.45, 0.45, (3,))
        yaw = rng.uniform(-0.5, 0.5)
        turn = axis_angle_to_matrix(np.array([0.0, 0.0, yaw]))
        orient = np.einsum("ij,tjk,kl->til", turn, axis_angle_to_matrix(wobble), _BASE_ORIENT[side])
        pose = axis_angle_to_matrix(_hand_pose_track(rng, side, T, fps))
        skin = np.array([0.85, 0.62, 0.5]) * rng.uniform(0.55, 1.1) + rng.uniform(-0.05, 0.05, 3)
        return _Hand(side, orient, pose, rng.normal(scale=0.8, size=10), transl, np.clip(skin, 0.1, 1.0))

    def _pose_hands(self, hands) -> None:
        models = self.models()
        for hand in hands:
            T = len(hand.transl)
            with torch.no_grad(), _single_torch_thread():
                out = models[hand.side](
                    torch.from_numpy(hand.global_orient),
                    torch.from_numpy(hand.hand_pose),
                    torch.from_numpy(np.broadcast_to(hand.betas, (T, 10)).copy()),
                )
            hand.vertices = out.vertices.numpy() + hand.transl[:, None]
            hand.joints = out.joints.numpy() + hand.transl[:, None]

    def _make_occluder(self, rng, hand: _Hand, T, K):
        """A box that crosses the line of sight to `hand` mid-sequence, between it and the camera."""
        frac = rng.uniform(0.35, 0.8)
        mid = hand.joints[:, 9] * frac  # on the camera ray through the middle-finger base
        t_cross = rng.uniform(0.3, 0.7) * T
        direction = rng.normal(size=3) * np.array([1.0, 1.0, 0.0])
        direction /= np.linalg.norm(direction) + 1e-12
        speed = rng.uniform(0.4, 0.9) * mid[:, 2].mean() * (K.cx / K.fx) * 2 / max(T, 1)  # crosses the view
        centers = mid + (np.arange(T) - t_cross)[:, None] * speed * direction
        half = rng.uniform(0.015, 0.05, 3) * mid[:, 2].mean() / 0.4
        spin = axis_angle_to_matrix(np.linspace(0, 1, T)[:, None] * rng.normal(scale=1.0, size=3))
        return centers, half, spin, rng.uniform(0.1, 0.9, 3)

    # ------------------------------------------------------------------ rendering

    def _render(self, plan: _Plan, t: int):
        H, W = self.height, self.width
        K = self.intrinsics(None)
        r0, c0 = plan.pan[t]
        image = plan.background[r0 : r0 + H, c0 : c0 + W].reshape(-1, 3).copy()
        verts, faces, colors, labels, offset = [], [], [], [], 0
        for hand in plan.hands:
            f = self.models()[hand.side].faces
            verts.append(hand.vertices[t]), faces.append(f + offset)
            colors.append(np.broadcast_to(hand.skin, (len(f), 3)))
            labels.append(np.full(len(f), LABEL_LEFT if hand.side == "left" else LABEL_RIGHT, np.uint8))
            offset += len(hand.vertices[t])
        for centers, half, spin, color in plan.occluders:
            verts.append(centers[t] + (_CUBE * half) @ spin[t].T), faces.append(_CUBE_FACES + offset)
            colors.append(np.broadcast_to(color, (12, 3)))
            labels.append(np.full(12, LABEL_OCCLUDER, np.uint8))
            offset += len(_CUBE)
        label_map = np.zeros(H * W, np.uint8)
        depth = np.full(H * W, np.inf)
        if verts:
            v, f = np.concatenate(verts), np.concatenate(faces)
            raster = rasterize(v, f, (K.fx, K.fy, K.cx, K.cy), H, W)
            shade = lambert(raster, vertex_normals(v, f), f, light_dir=plan.light_dir[t], ambient=0.3, diffuse=0.7)
            image[raster.pixels] = np.concatenate(colors)[raster.face] * shade[:, None]
            label_map[raster.pixels] = np.concatenate(labels)[raster.face]
            depth[raster.pixels] = raster.depth
        frame = np.clip(image * plan.gain[t] * 255.0 + 0.5, 0, 255).astype(np.uint8).reshape(H, W, 3)
        return frame, label_map.reshape(H, W), depth.reshape(H, W)


def _camera_trajectory(rng, T: int, fps: float) -> np.ndarray:
    """[T, 4, 4] smooth camera-to-world poses (see `SyntheticSource.read_camera_poses`)."""
    turn = axis_angle_to_matrix(_smooth(rng, T, fps, -0.3, 0.3, (3,)))  # [T, 3, 3]
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, :3, :3] = turn
    pose[:, :3, 3] = np.array([0.4, -1.5, 0.0]) + _smooth(rng, T, fps, -0.15, 0.15, (3,))
    return pose


def _cached_plan(source: SyntheticSource, index: int) -> _Plan:
    """Plans are cheap but not free (the MANO forward); keep the last few per source instance."""
    cache = source.__dict__.setdefault("_plan_cache", {})
    if index not in cache:
        if len(cache) >= 4:
            cache.pop(next(iter(cache)))
        cache[index] = source._make_plan(index)
    return cache[index]


def _texture(rng, H: int, W: int) -> np.ndarray:
    """A random indoor-ish texture [H, W, 3] in 0..1: gratings, blobs and a tiled pattern."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    palette = rng.uniform(0.1, 0.9, (3, 3))
    field = np.zeros((H, W))
    for _ in range(3):
        freq = rng.uniform(0.01, 0.15)
        theta = rng.uniform(0, np.pi)
        field += np.sin(freq * (x * np.cos(theta) + y * np.sin(theta)) + rng.uniform(0, 2 * np.pi))
    for _ in range(4):
        cy, cx, s = rng.uniform(0, H), rng.uniform(0, W), rng.uniform(5, 0.3 * max(H, W))
        field += 2.0 * np.exp(-((y - cy) ** 2 + (x - cx) ** 2) / (2 * s * s)) * rng.choice([-1, 1])
    tile = rng.integers(4, 16)
    checker = ((x // tile + y // tile) % 2) * rng.uniform(0.0, 0.3)
    w = (np.tanh(field) + 1) / 2  # 0..1 mix between palette colours
    img = palette[0] * w[..., None] + palette[1] * (1 - w[..., None]) + checker[..., None] * palette[2]
    img += rng.normal(scale=0.02, size=img.shape)
    return np.clip(img, 0, 1).astype(np.float32)
