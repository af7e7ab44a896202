"""A 3D recording of an evaluated split or an inferred video: one `.rrd` file for the Rerun viewer.

    rerun FILE.rrd        # the viewer, from the rerun-sdk package: pip install 'vidihand[viewer]'

One recording, the segments one after another on the timelines `frame` (a running index over
every frame written), `segment_frame` (the frame within its segment) and `time` (seconds, running
on across segments; an inferred video's own frame times). Entities (`ENTITIES`, with {source} the
escaped method name — "ground truth", ours, every compared method — and {side} left or right):

- `world`: the camera frame itself (OpenCV: x right, y down, z forward; `ViewCoordinates.RDF`);
- `world/camera`: the pinhole with the segment's intrinsics and image size, logged at each
  segment's first frame; `world/camera/image`: the frame (JPEG);
- `world/camera/image/{source}/{side}`: the 2D keypoints (21 joints projected with the intrinsics),
  joined by the hand's bones through the recording's annotation context;
- `world/hands/{source}/{side}/mesh` and `.../joints`: the MANO mesh (with vertex normals) and the
  3D joints (bones as keypoint connections), per frame, by source and side: each can be hidden;
- `plots/score/{source}/{side}`: the presence score of every predicted row (the highest per side);
  `plots/mpjpe_mm/...`, `plots/epe_px/...`: the per-frame errors of the hands a method detects (TP
  under docs/evaluation.md §2; a miss has no error here, its frame leaves a gap);
- `segment`: a text log naming each segment where it starts.

A hand shown in one frame and absent in the next is cleared there, so nothing lingers. Only rows
above the score threshold are drawn (as in `overlay.mp4`); the ground truth's rows always are.

Rerun is an optional dependency (the `viewer` extra), imported only when a recording is written.
Its file format is only guaranteed to be read by the viewer of the same or the next release,
hence the pin in pyproject.toml: open the file with the `rerun` of the version that wrote it
(`rerun --version`; `write_recording` returns it).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vidihand.conventions import HAND_BONES, NUM_JOINTS, SIDES
from vidihand.hands.drawing import SIDE_COLORS as SKELETON_COLORS
from vidihand.hands.geometry import project_points
from vidihand.hands.render import SIDE_COLORS, outward_faces, vertex_normals

VIEWER_HINT = "pip install 'vidihand[viewer]'"
CLASS_IDS = {side: k for k, side in enumerate(SIDES)}  # the annotation context's classes
JOINT_NAMES = ("wrist",) + tuple(
    f"{finger}_{k}" for finger in ("thumb", "index", "middle", "ring", "pinky") for k in range(1, 5)
)
ENTITIES = {
    "camera": "world/camera",
    "image": "world/camera/image",
    "keypoints": "world/camera/image/{source}/{side}",
    "mesh": "world/hands/{source}/{side}/mesh",
    "joints": "world/hands/{source}/{side}/joints",
    "score": "plots/score/{source}/{side}",
    "error": "plots/{metric}/{source}/{side}",
    "segment": "segment",
}


class ViewerMissing(RuntimeError):
    """The rerun-sdk is not installed; the message names the extra that brings it."""


@dataclass
class HandRows:
    """One source's hands in one segment: N rows, several per (frame, side) allowed (baselines).

    frame [N] int, side [N] "left"/"right", score [N] (1 for ground truth), vertices [N, 778, 3] and
    joints [N, 21, 3] camera frame, metres.
    """

    frame: np.ndarray
    side: Sequence[str]
    score: np.ndarray
    vertices: np.ndarray
    joints: np.ndarray
    ground_truth: bool = False


@dataclass
class FrameErrors:
    """Per-frame errors of one source: M samples at (frame [M], side [M]), {metric name: [M] values}."""

    frame: np.ndarray
    side: Sequence[str]
    values: dict[str, np.ndarray]


@dataclass
class RecordingSegment:
    """One segment (or video) of a recording.

    frames: called once, when the segment is written: [T, H, W, 3] uint8 (unpadded), or None (no
    stored frames: the pinhole is still logged, the image is not).
    times: [T] seconds from the segment's first frame.
    """

    name: str
    K: tuple[float, float, float, float]
    width: int
    height: int
    times: np.ndarray
    frames: Callable[[], np.ndarray | None]
    hands: dict[str, HandRows] = field(default_factory=dict)
    errors: dict[str, FrameErrors] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return len(self.times)


def require_rerun():
    """The rerun module, or `ViewerMissing` naming the extra to install."""
    try:
        import rerun
    except ImportError as exc:
        raise ViewerMissing(
            f"a .rrd recording needs the rerun-sdk, which is not installed ({exc}); {VIEWER_HINT} "
            "(or set the recording option to false)"
        ) from None
    return rerun


def source_color(side: str, ground_truth: bool, index: int) -> tuple[int, int, int, int]:
    """RGBA of a source's meshes: the overlay's side colour; the ground truth translucent, a compared
    method (index ≥ 1 among the predicted sources) darker, so sources tell apart when shown together."""
    r, g, b = SIDE_COLORS[side]
    if ground_truth:
        return (r, g, b, 110)
    k = 1.0 if index == 0 else max(0.35, 0.75 - 0.15 * (index - 1))
    return (int(r * k), int(g * k), int(b * k), 255)


def entity_part(name: str) -> str:
    """A method's name as one entity-path part (spaces, parentheses and slashes escaped)."""
    rr = require_rerun()
    return rr.escape_entity_path_part(name)


def _annotation_context(rr):
    """Classes left/right with the 21 joint names and the hand's bones as keypoint connections."""
    return rr.AnnotationContext(
        [
            rr.ClassDescription(
                info=rr.AnnotationInfo(id=CLASS_IDS[side], label=side, color=SKELETON_COLORS[side]),
                keypoint_annotations=[rr.AnnotationInfo(id=j, label=JOINT_NAMES[j]) for j in range(NUM_JOINTS)],
                keypoint_connections=list(HAND_BONES),
            )
            for side in SIDES
        ]
    )


def _by_frame_side(rows: HandRows, threshold: float) -> dict[tuple[int, str], list[int]]:
    """{(frame, side): row indices drawn} — every ground-truth row, predictions above `threshold`."""
    out: dict[tuple[int, str], list[int]] = {}
    for i, (f, s, score) in enumerate(zip(np.asarray(rows.frame).tolist(), rows.side, np.asarray(rows.score))):
        if rows.ground_truth or score > threshold:
            out.setdefault((int(f), s), []).append(i)
    return out


def _mesh(rr, rows: HandRows, idx: list[int], faces: np.ndarray, color) -> object:
    """One Mesh3D of the given rows (several rows of a side: one mesh, indices offset)."""
    verts, tris, normals = [], [], []
    for k, i in enumerate(idx):
        v = np.asarray(rows.vertices[i], np.float64)
        f = outward_faces(v, faces)
        verts.append(v)
        normals.append(vertex_normals(v, f))
        tris.append(f + k * len(v))
    return rr.Mesh3D(
        vertex_positions=np.concatenate(verts).astype(np.float32),
        vertex_normals=np.concatenate(normals).astype(np.float32),
        triangle_indices=np.concatenate(tris).astype(np.uint32),
        albedo_factor=color,
    )


def write_recording(
    path: str | os.PathLike,
    segments: Iterable[RecordingSegment],
    faces: Mapping[str, np.ndarray],
    threshold: float = 0.5,
    recording_id: str = "vidihand",
    application_id: str = "vidihand",
    jpeg_quality: int = 85,
) -> dict:
    """Write the recording of `segments` to `path` (a temporary file renamed into place when whole).

    Args:
        path: the `.rrd` file.
        segments: in timeline order; each one's frames are read when it is written.
        faces: {side: [F, 3]} MANO faces.
        threshold: predicted rows scoring above it are drawn.
        recording_id: the recording's id (stable across reruns of the same evaluation).
        jpeg_quality: of the stored frames.

    Returns:
        {"frames", "segments", "bytes", "rerun_version"}.

    Raises:
        ViewerMissing: the rerun-sdk is not installed.
    """
    rr = require_rerun()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    rec.set_log_time_enabled(False)  # wall-clock stamps would make every rerun's file differ
    rec.save(str(tmp))
    total = count = 0
    try:
        rec.log("/", _annotation_context(rr), static=True)
        rec.log("world", rr.ViewCoordinates.RDF, static=True)
        t_offset = 0.0
        for seg in segments:
            _write_segment(rr, rec, seg, faces, threshold, total, t_offset, jpeg_quality)
            total += seg.num_frames
            count += 1
            times = np.asarray(seg.times, np.float64)
            step = float(np.median(np.diff(times))) if len(times) > 1 else 1 / 30
            t_offset += float(times[-1]) + step if len(times) else 0.0
        rec.flush()
    finally:
        rec.disconnect()
    os.replace(tmp, path)
    return {"frames": total, "segments": count, "bytes": path.stat().st_size, "rerun_version": rr.__version__}


def _write_segment(rr, rec, seg: RecordingSegment, faces, threshold, first: int, t_offset: float, quality) -> None:
    """One segment's frames, hands, scores and errors on the timelines (see the module docstring)."""
    fx, fy, cx, cy = (float(k) for k in seg.K)
    frames = seg.frames()
    sources = list(seg.hands)
    predicted = [s for s in sources if not seg.hands[s].ground_truth]
    drawn = {s: _by_frame_side(seg.hands[s], threshold) for s in sources}
    best_score = {s: _best_scores(seg.hands[s]) for s in predicted}
    errors = {s: _errors_by_frame(e) for s, e in seg.errors.items()}
    part = {s: rr.escape_entity_path_part(s) for s in sources + [s for s in seg.errors if s not in sources]}
    shown: set[str] = set()  # entities holding data now: cleared when their hand goes

    def clear_all() -> None:
        for entity in sorted(shown):
            rec.log(entity, rr.Clear(recursive=False))
        shown.clear()

    for t in range(seg.num_frames):
        rec.set_time("frame", sequence=first + t)
        rec.set_time("segment_frame", sequence=t)
        rec.set_time("time", duration=t_offset + float(seg.times[t]))
        if t == 0:
            clear_all()  # the previous segment's hands, at this one's first frame (before its own)
            rec.log(ENTITIES["segment"], rr.TextLog(f"segment {seg.name} ({seg.num_frames} frames)"))
            rec.log(
                ENTITIES["camera"],
                rr.Pinhole(
                    focal_length=[fx, fy],
                    principal_point=[cx, cy],
                    width=int(seg.width),
                    height=int(seg.height),
                    image_plane_distance=0.1,
                ),
            )
        if frames is not None:
            ok, jpeg = cv2.imencode(
                ".jpg", cv2.cvtColor(frames[t], cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
            )
            if ok:
                rec.log(ENTITIES["image"], rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
        now: set[str] = set()
        for index, source in enumerate(sources):
            rows = seg.hands[source]
            colour_index = predicted.index(source) if source in predicted else 0
            for side in SIDES:
                idx = drawn[source].get((t, side))
                if not idx:
                    continue
                names = {k: ENTITIES[k].format(source=part[source], side=side) for k in ("keypoints", "mesh", "joints")}
                joints = np.concatenate([np.asarray(rows.joints[i], np.float64) for i in idx])
                ids = np.tile(np.arange(NUM_JOINTS), len(idx))
                color = source_color(side, rows.ground_truth, colour_index)
                rec.log(names["mesh"], _mesh(rr, rows, idx, np.asarray(faces[side], np.int64), color))
                rec.log(
                    names["joints"],
                    rr.Points3D(joints, class_ids=CLASS_IDS[side], keypoint_ids=ids, radii=0.003),
                )
                rec.log(
                    names["keypoints"],
                    rr.Points2D(
                        project_points(joints, (fx, fy, cx, cy)), class_ids=CLASS_IDS[side], keypoint_ids=ids, radii=2.0
                    ),
                )
                now.update(names.values())
        for entity in sorted(shown - now):
            rec.log(entity, rr.Clear(recursive=False))
        shown.clear()
        shown.update(now)
        for source in predicted:
            for side in SIDES:
                score = best_score[source].get((t, side))
                if score is not None:
                    rec.log(ENTITIES["score"].format(source=part[source], side=side), rr.Scalars(score))
        for source, by_key in errors.items():
            for side in SIDES:
                for metric, value in by_key.get((t, side), {}).items():
                    entity = ENTITIES["error"].format(metric=metric, source=part[source], side=side)
                    rec.log(entity, rr.Scalars(value))


def _best_scores(rows: HandRows) -> dict[tuple[int, str], float]:
    out: dict[tuple[int, str], float] = {}
    for f, s, score in zip(np.asarray(rows.frame).tolist(), rows.side, np.asarray(rows.score, np.float64).tolist()):
        key = (int(f), s)
        if np.isfinite(score) and score > out.get(key, -np.inf):
            out[key] = score
    return out


def _errors_by_frame(errors: FrameErrors) -> dict[tuple[int, str], dict[str, float]]:
    out: dict[tuple[int, str], dict[str, float]] = {}
    for k, (f, s) in enumerate(zip(np.asarray(errors.frame).tolist(), errors.side)):
        values = {m: float(v[k]) for m, v in errors.values.items() if np.isfinite(v[k])}
        if values:
            out.setdefault((int(f), s), {}).update(values)
    return out
