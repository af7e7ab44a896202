"""Hands in the world frame, from a camera trajectory: TUM files, Aria MPS trajectories, matching poses to frames.

A trajectory is camera-to-world poses (R_wc, t_wc) at its own timestamps: a world point is
p_w = R_wc · p_c + t_wc. Poses are matched to a video's frames by time: frame time + `offset_s`
(the trajectory's clock at the video's first frame), interpolated between the two poses that
bracket it (rotation by SO(3) slerp, translation linearly). A frame before the first pose, after
the last, or inside a gap longer than `max_gap_s` between two poses is flagged invalid and gets
no pose: nothing is extrapolated.

What the user gives: the trajectory of the camera that filmed the video (the one the intrinsics
belong to) in metres, and the clock offset. SLAM systems run on the video itself (DROID-SLAM,
DPVO, ORB-SLAM3, MASt3R-SLAM) write TUM files in the video's own time, offset 0. Aria MPS gives
the *device* pose T_world_device; pass the RGB camera's extrinsics T_device_camera from the
recording's calibration as `device_to_camera` (and the offset between the trajectory's
`tracking_timestamp_us` and the video's first frame).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from cache_schema import tables
from vidihand.motion.rotations import matrix_to_quaternion_xyzw, quaternion_xyzw_to_matrix
from vidihand.motion.tracks import HandTrack, hold_nearest

# Columns `with_world_columns` appends to a hands table.
WORLD_COLUMNS = {"joints3d_world": 21 * 3, "vertices_world": 778 * 3, "global_orient_world": 9}
WORLD_VALID = "world_valid"  # bool: the frame had a camera pose (else the world columns are null)
ARIA_COLUMNS = (
    "tracking_timestamp_us",
    "tx_world_device",
    "ty_world_device",
    "tz_world_device",
    "qx_world_device",
    "qy_world_device",
    "qz_world_device",
    "qw_world_device",
)


@dataclass
class Trajectory:
    """Camera-to-world poses at increasing times."""

    times: np.ndarray  # [N] seconds
    rotations: np.ndarray  # [N, 3, 3] R_wc
    translations: np.ndarray  # [N, 3] t_wc, metres
    source: str = "trajectory"

    def then(self, right: np.ndarray) -> Trajectory:
        """The poses composed with a fixed transform on the right, T_w· = T_wd · right (e.g. device → camera)."""
        R = self.rotations @ right[:3, :3]
        t = np.einsum("nrc,c->nr", self.rotations, right[:3, 3]) + self.translations
        return Trajectory(self.times, R, t, self.source)


def _sorted(times, quats_xyzw, translations, source: str) -> Trajectory:
    times = np.asarray(times, dtype=np.float64)
    order = np.argsort(times, kind="stable")
    if np.any(np.diff(times[order]) <= 0):
        dup = times[order][np.flatnonzero(np.diff(times[order]) <= 0)[0]]
        raise ValueError(f"{source}: two poses at time {dup}; a trajectory needs one pose per timestamp")
    R = quaternion_xyzw_to_matrix(np.asarray(quats_xyzw, dtype=np.float64)[order])
    return Trajectory(times[order], R, np.asarray(translations, dtype=np.float64)[order], source)


def read_tum(path: str | Path) -> Trajectory:
    """A TUM trajectory: one pose a line, `t tx ty tz qx qy qz qw` (camera-to-world), `#` comments."""
    rows = []
    for number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        values = line.replace(",", " ").split()
        if len(values) != 8:
            raise ValueError(f"{path}:{number}: a TUM line has 8 numbers (t tx ty tz qx qy qz qw), found {len(values)}")
        try:
            rows.append([float(v) for v in values])
        except ValueError:
            raise ValueError(f"{path}:{number}: not a number in {line!r}") from None
    if not rows:
        raise ValueError(f"{path}: no poses")
    data = np.asarray(rows)
    return _sorted(data[:, 0], data[:, 4:8], data[:, 1:4], str(path))


def read_aria_trajectory(path: str | Path, device_to_camera: np.ndarray | None = None) -> Trajectory:
    """An Aria MPS `closed_loop_trajectory.csv` (or open loop): T_world_device at `tracking_timestamp_us`.

    Args:
        path: the CSV.
        device_to_camera: [4, 4] T_device_camera of the camera that filmed the video; None: the
            device frame is taken as the camera's.
    """
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in ARIA_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"{path}: not an Aria MPS trajectory, columns {missing} missing")
        rows = [[float(row[c]) for c in ARIA_COLUMNS] for row in reader]
    if not rows:
        raise ValueError(f"{path}: no poses")
    data = np.asarray(rows)
    trajectory = _sorted(data[:, 0] * 1e-6, data[:, 4:8], data[:, 1:4], str(path))
    return trajectory if device_to_camera is None else trajectory.then(np.asarray(device_to_camera, dtype=np.float64))


def slerp(R0: np.ndarray, R1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """[N, 3, 3] the rotations a fraction w [N] of the way from R0 to R1 along the shortest arc."""
    q0, q1 = matrix_to_quaternion_xyzw(R0), matrix_to_quaternion_xyzw(R1)
    dot = (q0 * q1).sum(-1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)  # the shorter way round
    dot = np.abs(dot).clip(max=1.0)
    theta = np.arccos(dot)
    small = theta < 1e-8
    s = np.sin(np.where(small, 1.0, theta))
    a = np.where(small, 1 - w, np.sin((1 - w) * theta) / s)
    b = np.where(small, w, np.sin(w * theta) / s)
    return quaternion_xyzw_to_matrix(a[:, None] * q0 + b[:, None] * q1)


def poses_at(
    trajectory: Trajectory, times: np.ndarray, offset_s: float = 0.0, max_gap_s: float | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Camera-to-world poses at `times` + `offset_s`, interpolated; frames without one flagged.

    Args:
        trajectory: the camera's poses.
        times: [T] frame times, seconds (the video's `time_s`).
        offset_s: the trajectory's time at the video's time 0.
        max_gap_s: two poses further apart than this do not bracket a frame; None: 3 × the
            trajectory's median interval.

    Returns:
        R [T, 3, 3], t [T, 3] (identity and zero where invalid) and valid [T] bool.
    """
    query = np.asarray(times, dtype=np.float64) + offset_s
    tt = trajectory.times
    if max_gap_s is None:
        max_gap_s = 3 * float(np.median(np.diff(tt))) if len(tt) > 1 else 0.0
    right = np.searchsorted(tt, query, side="left").clip(0, len(tt) - 1)
    exact = np.isclose(tt[right], query, rtol=0, atol=1e-9)
    left = np.where(exact, right, (right - 1).clip(0))
    inside = (query >= tt[0] - 1e-9) & (query <= tt[-1] + 1e-9)
    valid = inside & (exact | (tt[right] - tt[left] <= max_gap_s))
    span = np.where(right > left, tt[right] - tt[left], 1.0)
    w = np.where(right > left, (query - tt[left]) / span, 0.0).clip(0, 1)
    R = slerp(trajectory.rotations[left], trajectory.rotations[right], w)
    t = (1 - w)[:, None] * trajectory.translations[left] + w[:, None] * trajectory.translations[right]
    R[~valid] = np.eye(3)
    t[~valid] = 0.0
    return R, t, valid


def with_world_columns(
    table: pa.Table, trajectory: Trajectory, offset_s: float = 0.0, max_gap_s: float | None = None
) -> pa.Table:
    """`table` (with `time_s`, e.g. infer's hands.parquet) plus the world-frame columns.

    `joints3d_world`, `vertices_world` (metres) and `global_orient_world` (row-major 3 × 3) are
    null in a frame without a camera pose, and `world_valid` says which frames have one; the
    camera-frame columns are unchanged.
    """
    if "time_s" not in table.column_names:
        raise ValueError("the hands table has no time_s column (infer writes one); the poses are matched by time")
    times = np.asarray(table.column("time_s"), dtype=np.float64)
    R, t, valid = poses_at(trajectory, times, offset_s, max_gap_s)
    joints = tables.hand_array(table, "joints3d")
    world = {
        "joints3d_world": joints @ np.swapaxes(R, 1, 2) + t[:, None],
        "vertices_world": tables.hand_array(table, "vertices") @ np.swapaxes(R, 1, 2) + t[:, None],
        "global_orient_world": R @ tables.hand_array(table, "global_orient"),
    }
    for name, length in WORLD_COLUMNS.items():
        values = world[name].reshape(len(times), length)
        keep = valid & np.isfinite(values).all(axis=1)
        flat = pa.array(np.ascontiguousarray(np.where(keep[:, None], values, 0), dtype=np.float32).reshape(-1))
        column = pa.FixedSizeListArray.from_arrays(flat, length, mask=pa.array(~keep))
        table = table.append_column(pa.field(name, pa.list_(pa.float32(), length)), column)
    return table.append_column(pa.field(WORLD_VALID, pa.bool_(), nullable=False), pa.array(valid))


def world_tracks(
    tracks: dict[str, HandTrack], trajectory: Trajectory, offset_s: float = 0.0, max_gap_s: float | None = None
) -> tuple[dict[str, HandTrack], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """The tracks moved into the trajectory's world, and the camera's poses at their frames.

    MANO turns with its root, so the world-frame hand is the camera-frame one with R_wc·R_wrist
    and R_wc·wrist + t_wc. A frame without a camera pose is absent in the world tracks (its
    values held from the nearest frame that has one, as for any absent frame).

    Returns:
        ({side: world-frame HandTrack}, (R_wc [T, 3, 3], t_wc [T, 3], valid [T])), the poses of
        invalid frames held from the nearest valid one (what a camera node shows there).
    """
    first = next(iter(tracks.values()))
    R, t, valid = poses_at(trajectory, first.times, offset_s, max_gap_s)
    R_held, t_held = R.copy(), t.copy()
    hold_nearest(valid, R_held, t_held)
    moved = {}
    for side, track in tracks.items():
        go = R_held @ track.global_orient
        wrist = np.einsum("trc,tc->tr", R_held, track.wrist) + t_held
        moved[side] = HandTrack(
            side, track.frames, track.times, track.present & valid, go, track.hand_pose, track.betas, wrist
        )
    return moved, (R_held, t_held, valid)
