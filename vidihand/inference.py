"""Inference on a user's video: every frame gets a prediction (no Ray, no Hydra here).

Windows. The video is cut into windows of the bundle's segment length T (4k+1) starting at
0, T, 2T, …; the last window is moved back so that it ends on the last frame, and so overlaps
the one before it. Overlap rule: a frame covered by two windows keeps the prediction of the
*earlier* window (the last window contributes only the frames after the previous window's end),
so every frame's prediction comes from exactly one window and a longer video never changes the
predictions of its earlier frames. A video shorter than one window is padded at the end by
repeating its last frame (a frozen scene, which keeps the hands in view and the temporal
context plausible; black frames would read as the hands leaving), and the padded frames'
predictions are dropped.

Intrinsics (original pixels), first found wins: a sidecar JSON as in `dataset=video`
(`<stem>.json` beside a video, `intrinsics.json` in a frame folder), explicit values, a
horizontal field of view (centred principal point), else `DEFAULT_HFOV_DEG` with a warning.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np

from vidihand.sources.base import Intrinsics, SourceError
from vidihand.sources.video import (
    FOLDER_SIDECAR,
    IMAGE_EXTENSIONS,
    VIDEO_EXTENSIONS,
    images_in,
    read_folder_image,
    read_sidecar,
)

# A pinhole of 70 degrees horizontal field of view: between a phone's main camera in landscape
# (about 65-70 degrees) and the undistorted head cameras of egocentric datasets (70-90 degrees).
DEFAULT_HFOV_DEG = 70.0


@dataclass(frozen=True)
class Window:
    """Frames `start … start + length - 1` go through the model; `keep_from … keep_to - 1` are kept."""

    start: int
    length: int
    keep_from: int
    keep_to: int


def plan_windows(num_frames: int, window: int) -> list[Window]:
    """Windows covering every frame once (the module's rule). A short video gives one window
    starting at 0 whose frames past the end are padding."""
    if num_frames < 1:
        raise ValueError("a video needs at least one frame")
    if num_frames <= window:
        return [Window(0, window, 0, num_frames)]
    starts = list(range(0, num_frames - window + 1, window))
    out = [Window(s, window, s, s + window) for s in starts]
    covered = starts[-1] + window
    if covered < num_frames:
        out.append(Window(num_frames - window, window, covered, num_frames))
    return out


def window_frames(frames: np.ndarray, w: Window) -> np.ndarray:
    """The window's [T, H, W, 3] frames, the last frame repeated past the end of the video."""
    clip = frames[w.start : w.start + w.length]
    if len(clip) < w.length:
        clip = np.concatenate([clip, np.repeat(clip[-1:], w.length - len(clip), axis=0)])
    return clip


# The decoder outputs a `hands` row carries, per frame and slot (cache_schema/tables.py: HAND_ARRAY_COLUMNS).
ROW_OUTPUTS = ("joints3d", "vertices", "global_orient", "hand_pose", "betas")


def decoder_hands(out, segment_id: str, frames: range, first_frame: int = 0):
    """The `hands` rows of one segment's decoder output: both slots of every frame in `frames`.

    Every frame and slot is a row, shown or not: score = sigmoid of the visibility logit, and
    readers threshold it (the evaluator drops rows with score <= 0.5). `predict` keeps every frame
    of a cached segment; `infer` keeps a window's own frames, numbered in the video.

    Args:
        out: the decoder's `DecoderOutput` for a batch of one segment (vis_logit [1, T, 2], ...).
        segment_id: the rows' segment id (`infer`: the video's name).
        frames: which of the T output frames become rows.
        first_frame: added to an output frame's index to give its row's `frame`.

    Returns:
        A `hands` table (cache_schema/tables.py), by frame, then slot (left, right), camera frame, metres.
    """
    import torch

    from cache_schema import tables
    from vidihand.conventions import SIDES

    score = torch.sigmoid(out.vis_logit[0]).float().cpu().numpy()  # [T, 2]
    arrays = {name: getattr(out, name)[0].float().cpu().numpy() for name in ROW_OUTPUTS}  # [T, 2, ...]
    rows: dict[str, list] = {name: [] for name in ("segment_id", "frame", "side", "score", *arrays)}
    for frame in frames:
        for slot, side in enumerate(SIDES):
            rows["segment_id"].append(segment_id)
            rows["frame"].append(first_frame + frame)
            rows["side"].append(side)
            rows["score"].append(float(score[frame, slot]))
            for name, values in arrays.items():
                rows[name].append(values[frame, slot])
    return tables.hands_table(**rows)


# Lens models a sidecar may name ("model"), with their coefficients in the sidecar's keys; a sidecar
# without "model" and without coefficients is a pinhole. OpenCV's names and orders: `opencv` is
# cv2.undistort's pinhole + rational distortion (dist8 = k1 k2 p1 p2 k3 k4 k5 k6), `fisheye`
# cv2.fisheye's Kannala–Brandt (k1..k4).
LENS_COEFFICIENTS = {"opencv": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"), "fisheye": ("k1", "k2", "k3", "k4")}


@dataclass(frozen=True)
class Lens:
    """A sidecar's distortion: the model and its coefficients (LENS_COEFFICIENTS' order)."""

    model: str  # opencv | fisheye
    coefficients: tuple

    def describe(self) -> dict:
        return {"model": self.model, **dict(zip(LENS_COEFFICIENTS[self.model], self.coefficients))}


def read_lens(path: Path) -> Lens | None:
    """The lens model of a sidecar (None: a pinhole); a bad one is a SourceError naming the file."""
    import json

    body = json.loads(path.read_text())  # read_sidecar has already refused what is not a JSON object
    model = body.get("model")
    every = {k for keys in LENS_COEFFICIENTS.values() for k in keys}
    if model is None:
        model = "opencv" if every & set(body) else "pinhole"
    if model == "pinhole":
        return None
    if model not in LENS_COEFFICIENTS:
        raise SourceError(
            f"{path}: lens model {model!r} unknown; allowed: pinhole, opencv (k1..k6, p1, p2), fisheye (k1..k4)"
        )
    stray = sorted((every - set(LENS_COEFFICIENTS[model])) & set(body))
    if stray:
        raise SourceError(f"{path}: {stray} are not coefficients of the {model} model {LENS_COEFFICIENTS[model]}")
    try:
        values = tuple(float(body.get(k, 0.0)) for k in LENS_COEFFICIENTS[model])
    except (TypeError, ValueError):
        raise SourceError(f"{path}: the {model} coefficients must be numbers") from None
    if not all(math.isfinite(v) for v in values):
        raise SourceError(f"{path}: the {model} coefficients must be finite, got {values}")
    return Lens(model, values)


class Undistortion:
    """Frames of a distorted camera warped to the pinhole with the same K and size (the camera every
    output then refers to): each output pixel samples the raw frame where the lens put its ray
    (vidihand/sources/lenses.py builds the maps once; `cv2.remap`, bilinear, black outside)."""

    def __init__(self, lens: Lens, k: Intrinsics, width: int, height: int):
        from vidihand.sources.lenses import kannala_brandt_undistortion_maps, rational_undistortion_maps

        K = np.array([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]], dtype=np.float64)
        maps = kannala_brandt_undistortion_maps if lens.model == "fisheye" else rational_undistortion_maps
        self.lens, self.map_x, self.map_y = lens, *maps(K, np.asarray(lens.coefficients), width, height)

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        return cv2.remap(frame, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def input_lens(path: Path, k: Intrinsics, width: int, height: int) -> Undistortion | None:
    """The undistortion of an input whose sidecar names a lens model, else None (a pinhole)."""
    sidecar = sidecar_path(path)
    lens = read_lens(sidecar) if sidecar.exists() else None
    return Undistortion(lens, k, width, height) if lens else None


def hfov_intrinsics(width: int, height: int, hfov_deg: float) -> Intrinsics:
    if not 0 < hfov_deg < 180:
        raise ValueError(f"infer.hfov_deg={hfov_deg} must be in (0, 180) degrees")
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    return Intrinsics(f, f, width / 2, height / 2)


def sidecar_path(path: Path) -> Path:
    return path / FOLDER_SIDECAR if path.is_dir() else path.with_suffix(".json")


def resolve_intrinsics(
    path: Path, width: int, height: int, explicit: dict | None = None, hfov_deg: float | None = None
) -> tuple[Intrinsics, str]:
    """(intrinsics of the original frames, where they came from: sidecar | explicit | hfov | default)."""
    sidecar = sidecar_path(path)
    if sidecar.exists():
        return read_sidecar(sidecar, width, height), "sidecar"
    if explicit:
        missing = [k for k in ("fx", "fy", "cx", "cy") if explicit.get(k) is None]
        if missing:
            raise ValueError(f"infer.intrinsics is missing {missing}; give fx, fy, cx, cy in original pixels")
        return Intrinsics(*(float(explicit[k]) for k in ("fx", "fy", "cx", "cy"))), "explicit"
    if hfov_deg is not None:
        return hfov_intrinsics(width, height, float(hfov_deg)), "hfov"
    return hfov_intrinsics(width, height, DEFAULT_HFOV_DEG), "default"


@dataclass
class VideoFrames:
    """A whole input held in memory (small clips, tests, notebooks): frames (RGB uint8, upright)
    and their times in seconds. `infer` and `HandModel.predict` never build one: they stream."""

    frames: np.ndarray  # [N, H, W, 3]
    times: np.ndarray  # [N] seconds from the first frame, from the container's timestamps (frame folders: i / fps)
    fps: float  # nominal rate (the container's average rate; frame folders: the configured one)
    kind: str  # video | frames
    rotation: int = 0  # counter-clockwise quarter turns the container's display matrix asked for (applied)
    variable_rate: bool = False  # the frame intervals differ by more than 1 % of the nominal one


@dataclass(frozen=True)
class InputInfo:
    """What an input says of itself before a frame is streamed (sizes upright)."""

    kind: str  # video | frames
    fps: float  # nominal rate (the container's average rate, 30 where it has none; frame folders: the configured one)
    width: int
    height: int
    rotation: int  # counter-clockwise quarter turns applied to every frame (the display matrix)
    count: int  # frames as the header says; the stream itself decides where the video ends


def probe_input(path: Path, frames_fps: float = 30.0) -> InputInfo:
    """An input's kind, rate and upright size; every problem is a `SourceError` naming the file."""
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder")
    if path.is_dir():
        images = images_in(path)
        if not images:
            raise SourceError(f"{path}: a folder without .jpg/.png frames; point infer.inputs at videos or frames")
        first = cv2.imread(str(images[0]), cv2.IMREAD_COLOR)
        if first is None:
            raise SourceError(f"{images[0]}: unreadable image; replace or remove it")
        return InputInfo("frames", float(frames_fps), first.shape[1], first.shape[0], 0, len(images))
    if path.suffix.lower() not in VIDEO_EXTENSIONS:
        raise SourceError(
            f"{path}: unsupported extension {path.suffix!r}; use a video ({', '.join(sorted(VIDEO_EXTENSIONS))}) "
            f"or a folder of {'/'.join(sorted(IMAGE_EXTENSIONS))} frames"
        )
    from vidihand.sources.video import probe_header

    header = probe_header(path, fix="re-encode it")
    return InputInfo("video", header.fps or 30.0, header.width, header.height, header.rotation, header.count)


def iter_input(path: Path, info: InputInfo, wanted=None, undistort=None):
    """The input's frames one at a time: (index, [H, W, 3] RGB uint8 upright, seconds from the first
    frame). A frame for which `wanted(index, seconds)` is false comes as None (decoded, not
    converted). Videos: PyAV (`vidihand.sources.video.decode_frames`, the decoder `dataset=video`
    uses), frames turned upright by the container's display matrix, each frame's time its
    presentation timestamp (a variable-frame-rate file keeps its real times). Frame folders: i / fps.
    Every problem is a `SourceError` naming the file. `undistort` (an `Undistortion`) warps each
    converted frame to the pinhole camera."""
    if undistort is not None:
        for i, frame, t in iter_input(path, info, wanted):
            yield i, None if frame is None else undistort(frame), t
        return
    if info.kind == "frames":
        for i, image in enumerate(images_in(path)):
            if wanted is not None and not wanted(i, i / info.fps):
                yield i, None, i / info.fps
                continue
            yield i, read_folder_image(image, info.width, info.height), i / info.fps
        return
    from vidihand.sources.video import decode_frames

    first, previous = None, None

    def relative(index: int, time_s: float) -> bool:
        return wanted(index, time_s - (time_s if first is None else first))

    for i, frame, time_s in decode_frames(path, "re-encode it", None if wanted is None else relative):
        first = time_s if first is None else first
        t = time_s - first  # time 0 = the first frame shown
        if frame is not None and frame.shape[:2] != (info.height, info.width):
            raise SourceError(f"{path}: frame {i} changes size; re-encode it at one size")
        if previous is not None and not t > previous:
            raise SourceError(
                f"{path}: frame timestamps do not increase (frame {i}); the container is damaged — re-encode it"
            )
        previous = t
        yield i, frame, t
    if first is None:
        raise SourceError(f"{path}: has no decodable video frames (empty, corrupt or truncated); re-encode it")


def is_variable_rate(times: np.ndarray, fps: float) -> bool:
    """The frame intervals differ from the nominal one by more than 1 % of it."""
    gaps = np.diff(times)
    return bool(len(gaps) and np.abs(gaps - 1.0 / fps).max() > 0.01 / fps)


def read_input(path: Path, frames_fps: float = 30.0) -> VideoFrames:
    """Read a video file or a frame folder whole (`iter_input`'s frames stacked): for small clips."""
    info = probe_input(path, frames_fps)
    frames, times = [], []
    for _, frame, t in iter_input(path, info):
        frames.append(frame)
        times.append(t)
    times = np.asarray(times, dtype=np.float64)
    variable = info.kind == "video" and is_variable_rate(times, info.fps)
    return VideoFrames(np.stack(frames), times, info.fps, info.kind, info.rotation, variable)


class SourceFrames:
    """An input's frames as a read-only sequence, decoded on demand: `frames[i]` in increasing
    order streams (going back starts the decoder again), so code written for an array of frames
    (the panels, the recording) draws from a video without holding it."""

    def __init__(self, path: Path, info: InputInfo, count: int, undistort=None):
        self.path, self.info, self.undistort = path, info, undistort
        self.shape = (count, info.height, info.width, 3)
        self.stream, self.at, self.frame = None, -1, None

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, index: int) -> np.ndarray:
        index = int(index)
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} of {len(self)}")
        if self.stream is None or index < self.at:
            self.stream, self.at = iter_input(self.path, self.info, lambda i, _: i >= index, self.undistort), -1
        while self.at < index:
            self.at, self.frame, _ = next(self.stream)
        return self.frame

    def __iter__(self):
        for _, frame, _ in iter_input(self.path, self.info, None, self.undistort):
            yield frame


class FrameSampler:
    """Which source frames the model sees at `rate` frames/s (`infer.fps`), decided frame by frame.

    The model sees the first frame of every tick j / rate, where a frame's tick is
    floor((t + half a source interval) * rate): a 60 fps source gives frames 0, 2, 4, …, a 120 fps
    one 0, 4, 8, … (the half interval absorbs timestamps rounded onto a coarse clock, e.g. 2/60 s
    written as 0.033 s), and a source at or below the rate gives every frame (it is used as is).
    `rate=None`: every frame."""

    def __init__(self, rate: float | None, source_fps: float):
        self.rate, self.half = rate, 0.5 / source_fps
        self.tick: int | None = None

    def __call__(self, t: float) -> bool:
        if self.rate is None:
            return True
        tick = math.floor((t + self.half) * self.rate)
        if self.tick is not None and tick <= self.tick:
            return False
        self.tick = tick
        return True


@dataclass
class ChunkFrames:
    """What one chunk saw of the source: the source frames it owns (those whose latest model frame
    is one of the chunk's) and whether the video ended inside it."""

    source: list  # source frame indices
    times: list  # their times (s)
    model: list  # their model-frame index, -1 for a frame the model did not see
    ended: bool = False
    model_frames: int = 0  # model frames counted up to where the chunk stopped reading


def stream_chunk(
    frames, source_fps: float, prepare, window: int, start: int, stop: int | None, rate, seen: ChunkFrames
):
    """The windows of model frames `start … stop - 1` (a chunk), streamed: (Window, [T, h, w, 3]).

    Windows start at start, start + T, … (`plan_windows`' grid, so that chunks cut at window
    boundaries give the windows of the whole video); the chunk in which the video ends also gives
    the last window, moved back to end on the last model frame (with the T - 1 model frames before
    `start` it keeps for that), or the padded window of a video shorter than T. At most T frames
    at model resolution are held (`prepare` resizes each as it arrives), plus the window handed out.

    Args:
        frames: `wanted -> iterator of (index, RGB or None, seconds)`, e.g. `iter_input` bound to a file.
        source_fps: the source's nominal rate (`FrameSampler`).
        prepare: [H, W, 3] source frame -> [h, w, 3] model frame.
        window: T.
        start, stop: the chunk's model frames (stop None: to the end of the video).
        rate: `infer.fps` (None: every frame is a model frame).
        seen: filled with the chunk's source frames.
    """
    from collections import deque

    sampler, lo = FrameSampler(rate, source_fps), max(0, start - window + 1)
    state = {"model": -1, "is_model": False}

    def wanted(index: int, t: float) -> bool:
        state["is_model"] = sampler(t)
        state["model"] += state["is_model"]
        m = state["model"]
        return state["is_model"] and lo <= m and (stop is None or m < stop)

    buffer: deque = deque(maxlen=window)  # the latest T model frames, model resolution
    next_start = covered = start
    for i, frame, t in frames(wanted):
        m = state["model"]
        if stop is not None and m >= stop:
            seen.model_frames = stop
            return
        if m >= start:
            seen.source.append(i)
            seen.times.append(t)
            seen.model.append(m if state["is_model"] else -1)
        if frame is None:
            continue
        buffer.append(prepare(frame))
        if m == next_start + window - 1:
            yield Window(next_start, window, next_start, next_start + window), np.stack(buffer)
            covered = next_start = next_start + window
    n = state["model"] + 1
    seen.ended, seen.model_frames = n > start or start == 0, n
    if covered < n:
        clip = np.stack(buffer)
        if n <= window:  # shorter than one window: padded with its last frame
            yield Window(0, window, 0, n), window_frames(clip, Window(0, window, 0, n))
        else:
            yield Window(n - window, window, covered, n), clip


def plan_chunks(count: int, window: int, chunk_windows: int) -> list[tuple[int, int | None]]:
    """Chunks of `chunk_windows` windows each, as (first model frame, end or None for the last):
    cut at window boundaries, from the header's frame count. The last chunk reads to the end of
    the stream, so a header that understates the length still covers every frame; one that
    overstates it leaves trailing chunks with nothing to do."""
    span = window * max(1, int(chunk_windows))
    count = max(1, int(count))
    starts = list(range(0, count, span)) or [0]
    return [(s, s + span if j < len(starts) - 1 else None) for j, s in enumerate(starts)]


def assemble_rows(hands, times: np.ndarray, k: Intrinsics, model_frame: np.ndarray | None = None):
    """`hands` rows (cache_schema/tables.py) made `infer`'s: then time_s, transl (camera-frame wrist, m),
    joints2d (original pixels), the rotations as axis-angle (MANO's own parameterisation), and
    model_frame (the model saw this frame; False: interpolated between the model frames around it).

    Args:
        hands: rows whose `frame` is a source frame index.
        times: [N] seconds of every source frame (indexed by `frame`).
        k: intrinsics of the original frames.
        model_frame: [rows] bool (None: all True).
    """
    import pyarrow as pa
    import torch

    from cache_schema import tables
    from vidihand.hands.geometry import matrix_to_axis_angle

    hands = tables.conform(hands, tables.HANDS_SCHEMA, "infer", "hands")
    frame = np.asarray(hands.column("frame"), dtype=np.int64)
    joints = tables.hand_array(hands, "joints3d")  # [N, 21, 3]
    go = torch.from_numpy(tables.hand_array(hands, "global_orient"))
    hp = torch.from_numpy(tables.hand_array(hands, "hand_pose"))
    hands = hands.append_column(pa.field("time_s", pa.float64(), nullable=False), pa.array(times[frame], pa.float64()))
    extra = {
        "transl": joints[:, 0],
        "joints2d": project(joints, k),
        "global_orient_aa": matrix_to_axis_angle(go).numpy(),
        "hand_pose_aa": matrix_to_axis_angle(hp).numpy(),
    }
    for name, length in EXTRA_COLUMNS.items():
        flat = pa.array(np.ascontiguousarray(extra[name], dtype=np.float32).reshape(-1), pa.float32())
        hands = hands.append_column(
            pa.field(name, pa.list_(pa.float32(), length)), pa.FixedSizeListArray.from_arrays(flat, length)
        )
    flags = np.ones(len(frame), bool) if model_frame is None else np.asarray(model_frame, bool)
    return hands.append_column(pa.field("model_frame", pa.bool_(), nullable=False), pa.array(flags, pa.bool_()))


# Columns `infer` adds to the `hands` schema (cache_schema/tables.py), after time_s.
EXTRA_COLUMNS = {"transl": 3, "joints2d": 42, "global_orient_aa": 3, "hand_pose_aa": 45}


def project(points: np.ndarray, k: Intrinsics) -> np.ndarray:
    """infer's joints2d: camera-frame points [..., 3] -> original pixels [..., 2] (no distortion).

    A joint nearer than 1 cm (at or behind the camera) has no pixel: NaN, never inf or a pixel
    mirrored through the principal point (`project_points`' depth rule, near="nan").
    """
    from vidihand.hands.geometry import project_points

    return project_points(points, (k.fx, k.fy, k.cx, k.cy), near="nan")


def overlay_frame(frame: np.ndarray, hands: list[tuple[str, np.ndarray, np.ndarray]], faces: dict, k: Intrinsics):
    """One original frame with each given hand drawn: its shaded mesh, then its skeleton, in the
    side's colour (left blue, right red).

    Args:
        frame: [H, W, 3] RGB uint8.
        hands: [(side, vertices [778, 3], joints3d [21, 3]) ...], camera frame, metres.
        faces: {side: [F, 3]} MANO faces.
        k: intrinsics of `frame`.
    """
    from types import SimpleNamespace

    from vidihand.hands.drawing import draw_hands
    from vidihand.hands.render import draw_mesh_overlay

    if not hands:
        return frame.copy()
    K = (k.fx, k.fy, k.cx, k.cy)
    out = draw_mesh_overlay(frame, [(side, v) for side, v, _ in hands], faces, K)
    return draw_hands(out, [SimpleNamespace(side=side, joints3d=j) for side, _, j in hands], K)


# H.264 in yuv420p is what every browser plays. A PyAV whose FFmpeg lacks libx264 falls back
# to MPEG-4 Part 2 (FFmpeg's own encoder, always built in), which browsers do not play: said by a warning.
OVERLAY_CODEC = "libx264"
OVERLAY_FALLBACK_CODEC = "mpeg4"
# Same pixels -> same bytes (a resumed run rewrites the overlay): x264's output depends on its
# thread count, so the count is fixed; and with this PyAV's x264 the macroblock-tree rate control
# (mbtree) made identical frames encode differently from run to run (seen here: 4 runs of the same
# 40 frames, 3 different files; the C-only build `asm=0` was repeatable, so it is x264's SIMD
# reading memory it never wrote). Without mbtree, CRF 18 gave one file over 8 runs and runs at the
# same speed (109 frames/s at 640x480 on one core here) at a somewhat higher bitrate.
OVERLAY_X264_OPTIONS = {"crf": "18", "preset": "veryfast", "threads": "2", "x264-params": "mbtree=0"}


class OverlayWriter:
    """overlay.mp4 with PyAV: H.264 (libx264), yuv420p, the input's size and frame times.

    Frame times: each frame is written at its source timestamp (`times`, seconds from the first
    frame) on the source's time grid, so a variable-frame-rate input stays variable and a
    constant one keeps its exact average rate. Size: 4:2:0 chroma needs even dimensions, so an
    odd width or height is padded by one pixel (a copy of the last column/row) on the right or
    bottom; `size` is what was written. The file appears whole at `close` (written beside it,
    then renamed), so a killed run never leaves half a video under the final name.
    """

    def __init__(self, path: Path, fps: float, width: int, height: int):
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path, self.tmp = path, path.with_name(f".{path.name}.tmp{os.getpid()}")
        self.width, self.height = int(width), int(height)
        self.size = (self.width + self.width % 2, self.height + self.height % 2)
        self.codec = OVERLAY_CODEC if OVERLAY_CODEC in av.codecs_available else OVERLAY_FALLBACK_CODEC
        # 1/90000 s, MPEG's clock: fine enough that rounding a timestamp moves it by < 6 us.
        self.time_base = Fraction(1, 90000)
        rate = Fraction(fps).limit_denominator(1001 * 1000)
        self.container = av.open(str(self.tmp), "w", format="mp4", options={"movflags": "+faststart"})
        self.stream = self.container.add_stream(self.codec, rate=rate)
        self.stream.width, self.stream.height = self.size
        self.stream.pix_fmt = "yuv420p"
        self.stream.time_base = self.time_base
        self.stream.codec_context.time_base = self.time_base
        if self.codec == OVERLAY_CODEC:
            self.stream.codec_context.options = dict(OVERLAY_X264_OPTIONS)
        self.name = "h264" if self.codec == OVERLAY_CODEC else self.codec

    def write(self, rgb: np.ndarray, time_s: float) -> None:
        import av

        if rgb.shape[:2] != (self.size[1], self.size[0]):
            rgb = np.pad(rgb, ((0, self.size[1] - rgb.shape[0]), (0, self.size[0] - rgb.shape[1]), (0, 0)), mode="edge")
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24").reformat(format="yuv420p")
        # The rows of FFmpeg's frame buffers are padded to an alignment and the padding is left
        # uninitialised; zeroed, nothing but the pixels reaches the encoder.
        for plane in frame.planes:
            if plane.line_size > plane.width:
                np.frombuffer(plane, np.uint8).reshape(-1, plane.line_size)[:, plane.width :] = 0
        frame.pts = int(round(time_s / self.time_base))
        frame.time_base = self.time_base
        for packet in self.stream.encode(frame):
            self.container.mux(packet)

    def close(self, keep: bool = True) -> None:
        """Flush and close; `keep=False` (an error while writing) deletes the partial file."""
        try:
            if keep:
                for packet in self.stream.encode():
                    self.container.mux(packet)
        finally:
            self.container.close()
        if keep:
            os.replace(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)
