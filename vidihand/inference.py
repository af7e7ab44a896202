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
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vidihand.sources.base import Intrinsics, SourceError
from vidihand.sources.video import FOLDER_SIDECAR, IMAGE_EXTENSIONS, VIDEO_EXTENSIONS, _images_in, _read_sidecar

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
        return _read_sidecar(sidecar, width, height), "sidecar"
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
    """A whole input, read once: frames (RGB uint8) and their times in seconds."""

    frames: np.ndarray  # [N, H, W, 3]
    times: np.ndarray  # [N] seconds from the container's timestamps (frame folders: i / fps)
    fps: float  # nominal rate (container header; frame folders: the configured one)
    kind: str  # video | frames


def find_inputs(inputs: list[str]) -> list[Path]:
    """Every video file and frame folder named by `inputs` (files, frame folders, folders of either)."""
    found: list[Path] = []
    for raw in inputs:
        path = Path(raw)
        if path.is_dir() and not _images_in(path):
            for child in sorted(path.iterdir()):
                if child.name.startswith(".") or child.suffix.lower() == ".json":
                    continue
                if child.is_dir() and not _images_in(child):
                    continue
                found.append(child)
        else:
            found.append(path)
    return found


def read_input(path: Path, frames_fps: float = 30.0) -> VideoFrames:
    """Read a video file or a frame folder whole; every problem is a `SourceError` naming the file.

    Videos are decoded by OpenCV's FFmpeg backend, which applies the container's rotation
    metadata (phone videos come out upright); frame times are each frame's presentation time,
    so a variable-frame-rate file keeps its real times.
    """
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder")
    if path.is_dir():
        images = _images_in(path)
        if not images:
            raise SourceError(f"{path}: a folder without .jpg/.png frames; point infer.inputs at videos or frames")
        frames = []
        for image in images:
            frame = cv2.imread(str(image), cv2.IMREAD_COLOR)
            if frame is None:
                raise SourceError(f"{image}: unreadable image; replace or remove it")
            if frames and frame.shape != frames[0].shape:
                raise SourceError(
                    f"{image}: is {frame.shape[1]}x{frame.shape[0]}, the folder's first frame is "
                    f"{frames[0].shape[1]}x{frames[0].shape[0]}; all frames of a folder must share one size"
                )
            frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
        return VideoFrames(np.stack(frames), np.arange(len(frames)) / float(frames_fps), float(frames_fps), "frames")
    if path.suffix.lower() not in VIDEO_EXTENSIONS:
        raise SourceError(
            f"{path}: unsupported extension {path.suffix!r}; use a video ({', '.join(sorted(VIDEO_EXTENSIONS))}) "
            f"or a folder of {'/'.join(sorted(IMAGE_EXTENSIONS))} frames"
        )
    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            raise SourceError(f"{path}: cannot be opened as a video (corrupt, truncated or not a video); re-encode it")
        fps = float(capture.get(cv2.CAP_PROP_FPS)) or 0.0
        frames, times = [], []
        while True:
            ok, frame = capture.read()
            if not ok or frame is None:
                break
            if frames and frame.shape != frames[0].shape:
                raise SourceError(f"{path}: frame {len(frames)} changes size; re-encode it at one size")
            times.append(float(capture.get(cv2.CAP_PROP_POS_MSEC)) / 1000.0)
            frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    finally:
        capture.release()
    if not frames:
        raise SourceError(
            f"{path}: has no decodable video frames (empty, audio-only, corrupt or truncated); re-encode it"
        )
    times = np.asarray(times, dtype=np.float64)
    if len(times) > 1 and not np.all(np.diff(times) > 0):  # a backend without timestamps: the nominal rate
        times = np.arange(len(frames)) / (fps or 30.0)
    return VideoFrames(np.stack(frames), times - times[0], fps or 30.0, "video")


def project(points: np.ndarray, k: Intrinsics) -> np.ndarray:
    """Pinhole projection [..., 3] -> [..., 2] pixels (OpenCV camera, no distortion)."""
    z = points[..., 2]
    return np.stack([k.fx * points[..., 0] / z + k.cx, k.fy * points[..., 1] / z + k.cy], axis=-1)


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


# H.264 first (what browsers play); OpenCV builds without an H.264 encoder fall back to MPEG-4 Part 2.
OVERLAY_CODECS = (("avc1", "h264"), ("mp4v", "mpeg4"))


def open_overlay_writer(path: Path, fps: float, width: int, height: int):
    """(cv2.VideoWriter, codec name) for an mp4 at the input's fps and size."""
    path.parent.mkdir(parents=True, exist_ok=True)
    for fourcc, name in OVERLAY_CODECS:
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), float(fps), (int(width), int(height)))
        if writer.isOpened():
            return writer, name
        writer.release()
    raise RuntimeError(f"{path}: this OpenCV build can encode neither H.264 nor MPEG-4; set infer.overlay=false")
