"""Which camera trajectory belongs to an input video (`infer.camera_poses`), and what it covered.

`infer.camera_poses` (conf/stages/infer.yaml):

- null: each input's sidecar when it has one. Beside a video `clip.mp4`: `clip.tum` (TUM) or
  `clip.trajectory.csv` (an Aria MPS `closed_loop_trajectory.csv`, renamed); inside a frame
  folder: `trajectory.tum` or `closed_loop_trajectory.csv`. An input without one is camera-frame only.
- a folder: the trajectory of video `NAME` is `NAME.tum`, `NAME.txt` (TUM) or `NAME.csv` (Aria) in it.
- a mapping {video name: spec}: that video's trajectory; the videos it does not name have none.
  A spec is a path, or {path, offset_s, device_to_camera, max_gap_s}: `offset_s` the trajectory's
  time at the video's first frame (0: a SLAM run on the video itself), `device_to_camera` the 4 × 4
  T_device_camera of the camera that filmed the video (Aria: from the recording's calibration),
  `max_gap_s` the longest interval between two poses that still brackets a frame (`world.poses_at`).

A file is read as Aria MPS when it is a `.csv` whose header names `tracking_timestamp_us`, else as
TUM (`t tx ty tz qx qy qz qw`, camera-to-world). A spec naming a file that is not there is an
error naming the video and the file, before any video is read.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vidihand.motion.world import Trajectory, poses_at, read_aria_trajectory, read_tum

SIDECARS_BESIDE = (".tum", ".trajectory.csv")  # appended to a video's stem
SIDECARS_INSIDE = ("trajectory.tum", "closed_loop_trajectory.csv")  # in a frame folder
FOLDER_SUFFIXES = (".tum", ".txt", ".csv")  # `{video}{suffix}` in an `infer.camera_poses` folder
SPEC_KEYS = ("path", "offset_s", "device_to_camera", "max_gap_s")


@dataclass(frozen=True)
class CameraPoses:
    """One video's trajectory and how its frames meet it."""

    path: str
    offset_s: float = 0.0
    device_to_camera: tuple | None = None  # 4 × 4, row-major nested lists
    max_gap_s: float | None = None

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in SPEC_KEYS}


def spec_of(value, where: str) -> CameraPoses:
    """A spec (a path, or a mapping of SPEC_KEYS) as `CameraPoses`; a malformed one names `where`."""
    if isinstance(value, (str, Path)):
        return CameraPoses(str(value))
    if not isinstance(value, dict) or "path" not in value or set(value) - set(SPEC_KEYS):
        raise ValueError(f"{where}={value!r}: give a trajectory file, or {{{', '.join(SPEC_KEYS)}}} with a path")
    d2c = value.get("device_to_camera")
    if d2c is not None and np.shape(d2c) != (4, 4):
        raise ValueError(f"{where}.device_to_camera must be a 4 x 4 matrix (T_device_camera), got {d2c!r}")
    gap = value.get("max_gap_s")
    return CameraPoses(
        str(value["path"]),
        float(value.get("offset_s") or 0.0),
        None if d2c is None else tuple(tuple(float(x) for x in r) for r in d2c),
        None if gap is None else float(gap),
    )


def sidecar_poses(path: Path) -> Path | None:
    """The trajectory sidecar of an input (a video file or a frame folder), or None."""
    candidates = (
        [path / name for name in SIDECARS_INSIDE]
        if path.is_dir()
        else [path.with_name(path.stem + s) for s in SIDECARS_BESIDE]
    )
    return next((c for c in candidates if c.is_file()), None)


def camera_poses_for(setting, video: str, path: Path) -> CameraPoses | None:
    """Video `video` (read from `path`)'s trajectory under `infer.camera_poses` = `setting` (the
    module's rule), or None; a named file that is not there is a ValueError naming both."""
    if setting is None:
        found = sidecar_poses(path)
        return None if found is None else CameraPoses(str(found))
    if isinstance(setting, dict):
        if video not in setting:
            return None
        poses = spec_of(setting[video], f"infer.camera_poses.{video}")
    else:
        folder = Path(setting)
        if not folder.is_dir():
            raise ValueError(
                f"infer.camera_poses={setting}: not a folder; give a folder of {{video}}.tum files, "
                "or a mapping {video: file}"
            )
        found = next((folder / f"{video}{s}" for s in FOLDER_SUFFIXES if (folder / f"{video}{s}").is_file()), None)
        return None if found is None else CameraPoses(str(found))
    if not Path(poses.path).is_file():
        raise ValueError(f"infer.camera_poses.{video}: {poses.path} is not a file; give the video's trajectory")
    return poses


def is_aria(path: Path) -> bool:
    if path.suffix.lower() != ".csv":
        return False
    with open(path) as f:
        return "tracking_timestamp_us" in f.readline()


def read_camera_poses(poses: CameraPoses) -> Trajectory:
    """The trajectory of a spec, read as Aria MPS or TUM (the module's rule)."""
    path = Path(poses.path)
    if is_aria(path):
        d2c = None if poses.device_to_camera is None else np.asarray(poses.device_to_camera, dtype=np.float64)
        return read_aria_trajectory(path, d2c)
    return read_tum(path)


def frame_ranges(flags: np.ndarray) -> list[list[int]]:
    """[[first, last], ...] of the runs of True in `flags` (inclusive frame numbers)."""
    padded = np.concatenate([[False], np.asarray(flags, bool), [False]])
    edges = np.flatnonzero(np.diff(padded.astype(np.int8)))
    return [[int(a), int(b) - 1] for a, b in zip(edges[::2], edges[1::2])]


def coverage(poses: CameraPoses, trajectory: Trajectory, frames: np.ndarray, times: np.ndarray) -> dict:
    """What summary.json says of a video's world frame: the file, its format, and which of the
    `frames` (at `times`, seconds) had a pose and which were flagged (outside the trajectory or in a gap)."""
    _, _, valid = poses_at(trajectory, times, poses.offset_s, poses.max_gap_s)
    flagged = np.zeros(int(frames.max()) + 1 if len(frames) else 0, bool)
    flagged[frames[~valid]] = True
    aria = is_aria(Path(poses.path))
    return {
        **poses.as_dict(),
        "format": "aria_mps" if aria else "tum",
        "frames_with_pose": int(valid.sum()),
        "frames_without_pose": frame_ranges(flagged),
        "device_frame_as_camera": aria and poses.device_to_camera is None,
    }


class WorldFrame:
    """One video's trajectory, read once, applied to its hands table stretch by stretch (infer
    streams its rows): the world-frame columns of each stretch, the `write_motion_files` arguments
    of the world-frame files, and what summary.json says of the whole video."""

    def __init__(self, spec: dict):
        self.poses = CameraPoses(**spec)
        self.trajectory = read_camera_poses(self.poses)

    def columns(self, rows):
        """`rows` (camera frame, with `time_s`) with the world-frame columns added."""
        from vidihand.motion.world import with_world_columns

        return with_world_columns(rows, self.trajectory, self.poses.offset_s, self.poses.max_gap_s)

    def motion_files(self) -> dict:
        return {"trajectory": self.trajectory, "offset_s": self.poses.offset_s, "max_gap_s": self.poses.max_gap_s}

    def coverage(self, frames: np.ndarray, times: np.ndarray) -> dict:
        """Of the video's `frames` [F] at `times` [F] (seconds): see `coverage`."""
        return coverage(self.poses, self.trajectory, frames, times)
