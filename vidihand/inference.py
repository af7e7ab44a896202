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
from vidihand.sources.video import FOLDER_SIDECAR, IMAGE_EXTENSIONS, VIDEO_EXTENSIONS, images_in, read_sidecar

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
    """A whole input, read once: frames (RGB uint8, upright) and their times in seconds."""

    frames: np.ndarray  # [N, H, W, 3]
    times: np.ndarray  # [N] seconds from the first frame, from the container's timestamps (frame folders: i / fps)
    fps: float  # nominal rate (the container's average rate; frame folders: the configured one)
    kind: str  # video | frames
    rotation: int = 0  # counter-clockwise quarter turns the container's display matrix asked for (applied)
    variable_rate: bool = False  # the frame intervals differ by more than 1 % of the nominal one


def find_inputs(inputs: list[str]) -> list[Path]:
    """Every video file and frame folder named by `inputs` (files, frame folders, folders of either);
    what else those folders hold (thumbnails, proxies, notes) is left out: `vidihand.sources.listing`."""
    from vidihand.sources.listing import list_inputs

    return list_inputs(inputs)[0]


def read_input(path: Path, frames_fps: float = 30.0) -> VideoFrames:
    """Read a video file or a frame folder whole; every problem is a `SourceError` naming the file.

    Videos are decoded with PyAV (`vidihand.sources.video.decode_video`, as `dataset=video`
    decodes them): frames are turned upright by the container's display matrix (phone videos),
    and each frame's time is its presentation timestamp, so a variable-frame-rate file keeps its
    real times (the first frame is time 0). Intrinsics refer to the upright frames.
    """
    if not path.exists():
        raise SourceError(f"{path}: no such file or folder")
    if path.is_dir():
        images = images_in(path)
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
    from vidihand.sources.video import decode_video, probe_header

    header = probe_header(path, fix="re-encode it")
    frames, times = [], []
    for frame, time_s in decode_video(path, fix="re-encode it"):
        if frames and frame.shape != frames[0].shape:
            raise SourceError(f"{path}: frame {len(frames)} changes size; re-encode it at one size")
        frames.append(frame)
        times.append(time_s)
    if not frames:
        raise SourceError(f"{path}: has no decodable video frames (empty, corrupt or truncated); re-encode it")
    fps = header.fps or 30.0
    times = np.asarray(times, dtype=np.float64) - times[0]  # time 0 = the first frame shown
    if len(times) > 1 and not np.all(np.diff(times) > 0):
        raise SourceError(
            f"{path}: frame timestamps do not increase (frame {int(np.argmin(np.diff(times) > 0)) + 1}); "
            "the container is damaged — re-encode it"
        )
    gaps = np.diff(times)
    variable = bool(len(gaps) and np.abs(gaps - 1.0 / fps).max() > 0.01 / fps)
    return VideoFrames(np.stack(frames), times, fps, "video", header.rotation, variable)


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
