"""Per-hand motion tracks from a `hands` table: the MANO parameters of one side, frame by frame.

Every exporter (glTF, BVH, npz) reads the same `HandTrack`, so they agree on which frames a hand is
present in and on what a missing row holds. A hand is present in a frame when its row exists,
carries MANO parameters (`global_orient`, `hand_pose`, `betas`) and scores above the threshold.
An absent frame keeps the parameters of the nearest present frame (held, never invented), so that
a format without a visibility channel (BVH) shows the hand still rather than jumping to a rest
pose; the formats that have one (glTF scale, npz mask) mark it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from cache_schema import tables
from vidihand.conventions import SIDES


@dataclass
class HandTrack:
    """One side's MANO parameters over the video's frames (camera frame, OpenCV axes, metres).

    `wrist` is where the wrist joint is (the project's translation: `joints3d[:, 0]`), not MANO's
    own `trans` (docs/conventions.md, "Pose and translation").
    """

    side: str
    frames: np.ndarray  # [T] int64, the video's frame numbers
    times: np.ndarray  # [T] float64 seconds
    present: np.ndarray  # [T] bool
    global_orient: np.ndarray  # [T, 3, 3]
    hand_pose: np.ndarray  # [T, 15, 3, 3] relative to the flat hand
    betas: np.ndarray  # [T, 10]
    wrist: np.ndarray  # [T, 3]

    @property
    def rotations(self) -> np.ndarray:
        """[T, 16, 3, 3] MANO's local joint rotations, joint 0 the global one."""
        return np.concatenate([self.global_orient[:, None], self.hand_pose], axis=1)

    def reference_betas(self) -> np.ndarray:
        """[10] the mean shape over the present frames (all frames when none is): the bind shape."""
        chosen = self.betas[self.present] if self.present.any() else self.betas
        return chosen.mean(axis=0)


def frame_times(table: pa.Table, frames: np.ndarray, fps: float | None) -> np.ndarray:
    """Seconds of `frames`: the table's `time_s` (what `infer` writes), else frame / fps."""
    if "time_s" in table.column_names:
        frame_col = np.asarray(table.column("frame"), dtype=np.int64)
        time_col = np.asarray(table.column("time_s"), dtype=np.float64)
        lookup = dict(zip(frame_col.tolist(), time_col.tolist()))
        return np.array([lookup[int(f)] for f in frames], dtype=np.float64)
    if not fps:
        raise ValueError("the hands table has no time_s column; give the frame rate (fps) to time its frames")
    return frames.astype(np.float64) / float(fps)


def hand_tracks(table: pa.Table, score_threshold: float = 0.5, fps: float | None = None) -> dict[str, HandTrack]:
    """{side: HandTrack} over every frame number of `table` (one video's rows).

    Args:
        table: a `hands` table of one video (e.g. `infer`'s hands.parquet), any row order.
        score_threshold: a row scoring at or below it is absent.
        fps: frame rate, used only when the table has no `time_s` column.
    """
    frame_col = np.asarray(table.column("frame"), dtype=np.int64)
    frames = np.unique(frame_col)
    times = frame_times(table, frames, fps)
    sides = np.asarray(table.column("side").to_pylist())
    score = np.asarray(table.column("score").to_numpy(zero_copy_only=False), dtype=np.float64)
    arrays = {name: tables.hand_array(table, name) for name in ("global_orient", "hand_pose", "betas", "joints3d")}
    position = {int(f): i for i, f in enumerate(frames)}
    tracks = {}
    for side in SIDES:
        T = len(frames)
        go = np.tile(np.eye(3), (T, 1, 1))
        hp = np.tile(np.eye(3), (T, 15, 1, 1))
        betas = np.zeros((T, 10))
        wrist = np.zeros((T, 3))
        have = np.zeros(T, dtype=bool)  # a row with MANO parameters
        present = np.zeros(T, dtype=bool)
        for row in np.flatnonzero(sides == side):
            t = position[int(frame_col[row])]
            values = (arrays["global_orient"][row], arrays["hand_pose"][row], arrays["betas"][row])
            if any(np.isnan(v).any() for v in values):
                continue
            go[t], hp[t], betas[t] = values
            wrist[t] = arrays["joints3d"][row, 0]
            have[t] = True
            present[t] = bool(score[row] > score_threshold) and np.isfinite(wrist[t]).all()
        hold_nearest(have, go, hp, betas, wrist)
        tracks[side] = HandTrack(side, frames, times, present, go, hp, betas, wrist)
    return tracks


def hold_nearest(have: np.ndarray, *arrays: np.ndarray) -> None:
    """Fill the frames without parameters from the nearest frame that has them, in place."""
    if have.all() or not have.any():
        return
    known = np.flatnonzero(have)
    for t in np.flatnonzero(~have):
        source = known[np.argmin(np.abs(known - t))]
        for a in arrays:
            a[t] = a[source]
