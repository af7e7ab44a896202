"""World-frame joint errors: W-MPJPE and WA-MPJPE, as WHAM, SLAHMR and HaWoR report them.

A rigid motion keeps distances, so moving a prediction and its ground truth into the world by the
same (dataset) camera pose and comparing them as they are gives back the camera-frame error of the
joints without root alignment. The world-frame metrics instead ask how well a window of predicted
frames holds together in the world once the two worlds are tied together by one similarity:

- **W-MPJPE**: the similarity (rotation, translation, scale: Umeyama) that best maps the predicted
  world joints of the window's first two matched frames onto the ground truth's, applied to every
  frame of the window; then the mean joint distance of every matched frame. Drift, a wrong scale or
  a wrong motion after the first two frames all show.
- **WA-MPJPE**: the same with one similarity fitted to every matched frame of the window.

Here a window is one segment and one side (HaWoR cuts 100-frame chunks; our segments are the
evaluation windows, 81 frames on real data), and a frame takes part when its ground-truth hand is a
true positive of the protocol's matching (`metrics.detect`) and the frame has a camera pose. A
window with fewer than two such frames is left out. The predicted world joints are the frame's
camera-to-world pose applied to the predicted camera-frame joints, the ground truth's likewise.

Shapes are in the docstrings; units are metres inside, millimetres in what `world_metrics` returns.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from cache_schema.tables import camera_pose_arrays, hand_array
from vidihand.conventions import SIDES

MIN_WINDOW_FRAMES = 2  # a window needs two matched frames with a pose (W-MPJPE fits on two)
_EPS = 1e-12


def similarity_fit(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama (1991): the similarity minimising Σᵢ ‖dstᵢ − (s·R·srcᵢ + t)‖².

    Args:
        src: [N, 3] points to move (N ≥ 1).
        dst: [N, 3] where they should land.

    Returns:
        s (scale, 1 when src has no spread), R [3, 3] (a rotation, det +1), t [3].
    """
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)  # [3]
    a, b = src - mu_src, dst - mu_dst  # [N, 3]
    var = (a * a).sum() / len(src)  # mean squared spread of src
    cov = b.T @ a / len(src)  # [3, 3] Σ_dst,src
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0  # a reflection is not a rotation: flip the weakest axis
    R = (U * S) @ Vt  # U · diag(S) · Vᵀ
    s = float((D * S).sum() / var) if var > _EPS else 1.0
    return s, R, mu_dst - s * R @ mu_src


def apply_similarity(s: float, R: np.ndarray, t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """s·R·p + t for every point: [..., 3] → [..., 3]."""
    return s * np.asarray(points, np.float64) @ R.T + t


def to_world(rotation: np.ndarray, translation: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """Camera-frame joints into the world by their frame's camera-to-world pose.

    Args:
        rotation: [N, 3, 3] camera → world rotation per sample.
        translation: [N, 3] camera → world translation per sample.
        joints: [N, J, 3] camera frame.

    Returns:
        [N, J, 3] world frame, X_world = R·X_cam + t.
    """
    return np.einsum("nij,nkj->nki", rotation, joints) + translation[:, None]


def first_two_frames_aligned(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """The window's predicted joints moved by the similarity fitted on its first two frames.

    Args:
        pred: [F, J, 3] predicted world joints of the window's matched frames, in frame order (F ≥ 2).
        gt: [F, J, 3] ground-truth world joints of the same frames.

    Returns:
        [F, J, 3] aligned prediction.
    """
    s, R, t = similarity_fit(pred[:2].reshape(-1, 3), gt[:2].reshape(-1, 3))
    return apply_similarity(s, R, t, pred)


def whole_window_aligned(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """The window's predicted joints moved by the similarity fitted on all its frames: [F, J, 3] → [F, J, 3]."""
    s, R, t = similarity_fit(pred.reshape(-1, 3), gt.reshape(-1, 3))
    return apply_similarity(s, R, t, pred)


def window_errors(
    window: np.ndarray, frame: np.ndarray, pred_world: np.ndarray, gt_world: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """W-MPJPE and WA-MPJPE samples (mean joint distance per sample, m), window by window.

    Args:
        window: [N] window id of each sample (one id per segment and side).
        frame: [N] frame of each sample within its segment (one sample per window and frame).
        pred_world: [N, J, 3] predicted world joints.
        gt_world: [N, J, 3] ground-truth world joints.

    Returns:
        w [N] and wa [N], NaN for the samples of windows with fewer than MIN_WINDOW_FRAMES samples.
    """
    w, wa = np.full(len(window), np.nan), np.full(len(window), np.nan)
    order = np.lexsort((frame, window))  # by window, then frame: each window's samples in frame order
    starts = np.flatnonzero(np.r_[True, window[order][1:] != window[order][:-1]]) if len(order) else []
    for begin, end in zip(starts, [*starts[1:], len(order)]):
        rows = order[begin:end]
        if len(rows) < MIN_WINDOW_FRAMES:
            continue
        pred, gt = pred_world[rows], gt_world[rows]
        w[rows] = np.linalg.norm(first_two_frames_aligned(pred, gt) - gt, axis=-1).mean(axis=-1)
        wa[rows] = np.linalg.norm(whole_window_aligned(pred, gt) - gt, axis=-1).mean(axis=-1)
    return w, wa


def _mm(values: np.ndarray) -> float | None:
    return float(values.mean() * 1000.0) if len(values) else None


def world_metrics(
    samples: pa.Table,
    ground_truth: pa.Table,
    predictions: pa.Table,
    cameras: pa.Table,
    poses: pa.Table | None,
    missing: str = "",
) -> dict:
    """W-MPJPE and WA-MPJPE (mm) of the true positives of one evaluation, pooled and per side.

    Args:
        samples: `EvaluationDetails.samples` of the evaluation (its TPs name the matched rows).
        ground_truth, predictions: the `hands` tables those rows index.
        cameras: the scored `cameras` table (which dataset each segment belongs to).
        poses: `camera_poses` rows of the scored segments, or None when there are none to read.
        missing: why `poses` is None (said in `reason`).

    Returns:
        {"w_mpjpe", "wa_mpjpe" (mm or None), "hands" (samples scored), "windows", "left_out"
        ({"no_pose", "short_window"}: TPs not scored, and why), "per_side" {side: {"w_mpjpe",
        "wa_mpjpe", "hands"}}, "datasets_without_poses", "window": "segment",
        "reason" (None, or why there is no number)}.
    """
    tp = samples.filter(pc.equal(samples.column("status"), "tp"))
    n = tp.num_rows
    datasets = sorted(set(cameras.column("dataset").to_pylist()))
    posed = set() if poses is None else set(poses.column("segment_id").to_pylist())
    with_poses = {
        d for d, s in zip(cameras.column("dataset").to_pylist(), cameras.column("segment_id").to_pylist()) if s in posed
    }
    body = {
        "w_mpjpe": None,
        "wa_mpjpe": None,
        "hands": 0,
        "windows": 0,
        "left_out": {"no_pose": 0, "short_window": 0},
        "per_side": {side: {"w_mpjpe": None, "wa_mpjpe": None, "hands": 0} for side in SIDES},
        "datasets_without_poses": [d for d in datasets if d not in with_poses],
        "window": "segment",
        "reason": None,
    }
    if poses is None or not poses.num_rows:
        body["reason"] = missing or (
            f"no scored segment has camera poses (dataset(s) {', '.join(datasets)} carry none)"
        )
        body["left_out"]["no_pose"] = n
        return body
    segment_ids = tp.column("segment_id").to_pylist()
    frames = np.asarray(tp.column("frame").to_numpy(zero_copy_only=False), dtype=np.int64)
    sides = np.asarray(pc.equal(tp.column("side"), "right").to_numpy(zero_copy_only=False), dtype=np.int64)
    pose_keys = zip(poses.column("segment_id").to_pylist(), poses.column("frame").to_pylist())
    where = {(s, int(f)): i for i, (s, f) in enumerate(pose_keys)}
    pose_row = np.array([where.get((s, int(f)), -1) for s, f in zip(segment_ids, frames)], dtype=np.int64)
    has = pose_row >= 0
    body["left_out"]["no_pose"] = int((~has).sum())
    rotation, translation = camera_pose_arrays(poses)
    keep = np.flatnonzero(has)
    gt_rows = np.asarray(tp.column("gt_row").to_numpy(zero_copy_only=False), dtype=np.int64)[keep]
    pred_rows = np.asarray(tp.column("pred_row").to_numpy(zero_copy_only=False), dtype=np.int64)[keep]
    R, t = rotation[pose_row[keep]], translation[pose_row[keep]]
    gt_world = to_world(R, t, hand_array(ground_truth.take(pa.array(gt_rows)), "joints3d"))
    pred_world = to_world(R, t, hand_array(predictions.take(pa.array(pred_rows)), "joints3d"))
    segment_code = {s: i for i, s in enumerate(sorted(set(segment_ids)))}
    window = np.array([2 * segment_code[segment_ids[i]] + sides[i] for i in keep], dtype=np.int64)
    w, wa = window_errors(window, frames[keep], pred_world, gt_world)
    scored = np.isfinite(w)
    body["left_out"]["short_window"] = int((~scored).sum())
    body["hands"] = int(scored.sum())
    body["windows"] = len(set(window[scored].tolist()))
    body["w_mpjpe"], body["wa_mpjpe"] = _mm(w[scored]), _mm(wa[scored])
    for code, side in enumerate(SIDES):
        mine = scored & (sides[keep] == code)
        body["per_side"][side] = {"w_mpjpe": _mm(w[mine]), "wa_mpjpe": _mm(wa[mine]), "hands": int(mine.sum())}
    if not body["hands"]:
        body["reason"] = (
            f"no window (segment and side) has {MIN_WINDOW_FRAMES} matched frames with a camera pose"
            if n
            else "no true positive to score"
        )
    return body
