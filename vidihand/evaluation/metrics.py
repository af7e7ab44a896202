"""Coverage-aware evaluation of one method's `hands` table against ground truth.

Implements the protocol of docs/evaluation.md to the letter (the paper's supplementary
"Evaluation Protocol and Metric Definitions", "Prediction--Ground-Truth Alignment",
"Coverage-Aware Evaluation Protocol" and "Per-Side Hand Detection Analysis"; the comparison of
several methods is `vidihand.evaluation.comparison`). Every step is vectorised over the whole corpus:

  1. resolve the tables against the cameras (segment index, global frame id, side code)
  2. per row: on-screen flag from the 21 joints, matching box from the 778 vertices
  3. greedy same-side IoU matching per frame → TP / FN / FP
  4. per-sample errors for TPs, canonical-hand placeholders for FNs
  5. corpus-level aggregation; jitter over runs of consecutive TPs

Units inside: meters, pixels, radians. Reported: mm, px, degrees, m, mm/frame².

Methods that predict joints only (21 camera-frame joints, no MANO parameters, no mesh): of the
nine metrics only GO-p reads something else than joints, the predicted wrist rotation
(`global_orient`); it is "not available for this method" (`NEEDS_BEYOND_JOINTS`), never a number.
No metric reads the predicted vertices, but step 3's matching box does: a table whose rows carry
no vertices is matched with the box of its 21 projected joints instead (recorded as
`matching_box: joints`). The joints lie inside the mesh, so that box is smaller by about the
fingers' thickness (a perfect prediction's IoU with the ground-truth box: 0.43-0.67 against the
mesh box's 0.83, 500 random poses of the synthetic MANO hand); at the IoU threshold 0.1 this
changes a match only for a prediction already far off, and the other eight metrics are computed
exactly as for a full table (same formulas, same joints). The ground truth still needs its vertices.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from cache_schema.tables import TableError, hand_array, validate_cameras, validate_hands
from vidihand.conventions import NUM_JOINTS, NUM_VERTICES, SIDES
from vidihand.hands.geometry import geodesic_distance, procrustes_align, project_points

SCORE_THRESHOLD = 0.5  # prediction rows with score <= 0.5 (or NaN) are "no hand"
Z_MIN = 0.01  # m: a joint must be farther than this to be on screen; depths are floored here
IOU_THRESHOLD = 0.1  # a candidate pair needs box IoU strictly above this
GT_BOX_SCALE = 1.1  # ground-truth boxes grow by 10% in width and height about their centre
METRIC_KEYS = ("facc", "recall", "f1", "mpjpe_p", "pa_mpjpe_p", "epe_p", "go_p", "ct_p", "jitter")
# What a metric needs beyond the predicted joints (a method without it: "not available for this method").
NEEDS_BEYOND_JOINTS = {"go_p": "the predicted wrist rotation (global_orient)"}
NOT_AVAILABLE = "not available for this method"
_BOX_CHUNK = 4096  # rows of vertices converted to float64 at a time (≈75 MB), bounds memory


# --------------------------------------------------------------------------- geometry


def joints_on_screen(joints: np.ndarray, K: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Which joints are in front of the camera and project into the unpadded image.

    Args:
        joints: [N, J, 3] camera frame (m).
        K: [N, 4] (fx, fy, cx, cy).
        size: [N, 2] (width, height) of the unpadded image.

    Returns:
        [N, J] bool: z > 0.01 and (u, v) in [0, W) × [0, H).
    """
    in_front = joints[..., 2] > Z_MIN
    # The floor only keeps the division finite; joints it changes are masked out by `in_front`.
    uv = project_points(joints, K, Z_MIN)
    w, h = size[:, None, 0], size[:, None, 1]
    return in_front & (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)


def projected_boxes(vertices: np.ndarray, K: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Image box of a mesh: min/max of its projected vertices, z floored at 0.01 m, not clipped.

    Args:
        vertices: [N, V, 3] camera frame (m).
        K: [N, 4] (fx, fy, cx, cy).
        scale: factor on the box's width and height, about its centre.

    Returns:
        [N, 4] boxes (x0, y0, x1, y1).
    """
    uv = project_points(vertices, K, Z_MIN)  # [N, V, 2]
    # Reduce u and v separately: a min over the middle axis of [N, V, 2] is ~6× slower in numpy.
    lo = np.stack([uv[..., 0].min(axis=1), uv[..., 1].min(axis=1)], axis=-1)
    hi = np.stack([uv[..., 0].max(axis=1), uv[..., 1].max(axis=1)], axis=-1)
    centre, half = (lo + hi) / 2, (hi - lo) / 2 * scale
    return np.concatenate([centre - half, centre + half], axis=1)


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of paired boxes a[i], b[i], in continuous coordinates; a zero union gives 0.

    Args:
        a: [N, 4] boxes (x0, y0, x1, y1).
        b: [N, 4] boxes.

    Returns:
        [N] IoU.
    """
    iw = np.clip(np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0]), 0, None)
    ih = np.clip(np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1]), 0, None)
    inter = iw * ih
    union = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]) + (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]) - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def root_relative(joints: np.ndarray) -> np.ndarray:
    """Joints minus the wrist: [N, 21, 3] → [N, 21, 3] (row 0 becomes zero)."""
    return joints - joints[:, :1]


def mean_joint_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean Euclidean distance over the joints: [N, J, 3] × [N, J, 3] → [N]."""
    return np.linalg.norm(a - b, axis=-1).mean(axis=-1)


def joint_pixel_errors(pred_joints, gt_joints, K, size) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint 2D errors for EPE.

    The predicted depth is floored at 0.01 m before projection; each distance is clamped at the
    image diagonal d_img = sqrt(W² + H²) so a joint projected from near z = 0 cannot dominate.

    Args:
        pred_joints: [N, 21, 3] predicted, camera frame (m).
        gt_joints: [N, 21, 3] ground truth, camera frame (m).
        K: [N, 4] (fx, fy, cx, cy).
        size: [N, 2] (width, height).

    Returns:
        [N, 21] clamped distances (px) and [N, 21] bool, the on-screen ground-truth joints.
    """
    mask = joints_on_screen(gt_joints, K, size)
    d_img = np.hypot(size[:, 0], size[:, 1])[:, None]
    err = np.linalg.norm(
        project_points(pred_joints, K, Z_MIN) - project_points(gt_joints, K, Z_MIN),
        axis=-1,
    )
    return np.minimum(err, d_img), mask


# --------------------------------------------------------------------------- table resolution


@dataclass(frozen=True)
class ResolvedCameras:
    """The `cameras` table resolved once: per segment its intrinsics, unpadded size and first frame."""

    segment_ids: pa.Array  # [S] string
    K: np.ndarray  # [S, 4] fx, fy, cx, cy
    size: np.ndarray  # [S, 2] unpadded width, height
    first_frame: np.ndarray  # [S] global id of each segment's frame 0
    total_frames: int


def _resolve_cameras(cameras: pa.Table) -> ResolvedCameras:
    validate_cameras(cameras)

    def col(name):
        return np.asarray(cameras.column(name).to_numpy(zero_copy_only=False), dtype=np.float64)

    num_frames = np.asarray(cameras.column("num_frames").to_numpy(zero_copy_only=False), dtype=np.int64)
    first = np.concatenate([[0], np.cumsum(num_frames)])[:-1].astype(np.int64)  # [S]
    return ResolvedCameras(
        segment_ids=cameras.column("segment_id").combine_chunks(),
        K=np.stack([col("fx"), col("fy"), col("cx"), col("cy")], axis=1),
        size=np.stack([col("width"), col("height")], axis=1),
        first_frame=first,
        total_frames=int(num_frames.sum()),
    )


@dataclass
class ResolvedHands:
    """The rows of one `hands` table that take part, resolved against the cameras ([N] each)."""

    table: pa.Table
    where: str
    row: np.ndarray  # row index in `table`
    segment: np.ndarray  # index into the cameras
    frame: np.ndarray  # frame within the segment
    side: np.ndarray  # 0 left, 1 right
    key: np.ndarray  # 2 · global frame id + side: one id per (segment, frame, side)
    score: np.ndarray
    joints: np.ndarray  # [N, 21, 3]
    K: np.ndarray  # [N, 4]
    size: np.ndarray  # [N, 2]
    on_screen: np.ndarray  # [N] bool: some joint on screen
    joint_on_screen: np.ndarray  # [N, 21] bool
    rotations: np.ndarray  # [N, 3, 3] global_orient, NaN where null
    box: np.ndarray | None = None  # [N, 4]
    box_source: str = "vertices"  # vertices | joints (a joints-only prediction table)

    def predicts_orientation(self) -> bool:
        """False for a table none of whose rows gives a wrist rotation (a joints-only method)."""
        return not len(self.row) or not np.isnan(self.rotations).reshape(len(self.row), 9).any(axis=1).all()

    def orient(self, idx: np.ndarray, why: str) -> np.ndarray:
        """[len(idx), 3, 3] wrist rotations of rows `idx`; a null one is an error naming the row."""
        values = self.rotations[idx]
        null = np.isnan(values).reshape(len(idx), 9).any(axis=1)
        if null.any():
            raise TableError(f"{self.label(int(idx[np.flatnonzero(null)[0]]))}: column 'global_orient' is null; {why}")
        return values

    def label(self, i: int) -> str:
        r = int(self.row[i])
        segment = self.table.column("segment_id")[r].as_py()
        return f"{self.where}: row {r} (segment {segment}, frame {int(self.frame[i])}, side {SIDES[self.side[i]]})"


def resolve_hands(
    table: pa.Table,
    cams: ResolvedCameras,
    rows: np.ndarray,
    where: str,
    box_scale: float | None,
    joints_box: bool = False,
) -> ResolvedHands:
    """The rows `rows` of a `hands` table resolved against the cameras: segment, frame, side, boxes
    scaled by `box_scale` (None: no box), on-screen flags; `where` names the table in errors.
    `joints_box`: rows without vertices (all of them: a joints-only method) are boxed by their joints."""
    whole = len(rows) == table.num_rows and (len(rows) == 0 or rows[-1] == len(rows) - 1)  # rows ascending
    sub = table if whole else table.take(pa.array(rows, pa.int64()))  # skip copying a whole mesh column
    segment = np.asarray(
        pc.index_in(sub.column("segment_id"), value_set=cams.segment_ids).to_numpy(zero_copy_only=False)
    )
    frame = np.asarray(sub.column("frame").to_numpy(zero_copy_only=False), dtype=np.int64)
    side = np.asarray(pc.equal(sub.column("side"), "right").to_numpy(zero_copy_only=False), dtype=np.int64)
    segment = segment.astype(np.int64)
    joints = hand_array(sub, "joints3d")
    K, size = cams.K[segment], cams.size[segment]
    on = joints_on_screen(joints, K, size)
    hands = ResolvedHands(
        table=table,
        where=where,
        row=rows,
        segment=segment,
        frame=frame,
        side=side,
        key=2 * (cams.first_frame[segment] + frame) + side,
        score=np.asarray(sub.column("score").to_numpy(zero_copy_only=False), dtype=np.float64),
        joints=joints,
        K=K,
        size=size,
        on_screen=on.any(axis=1),
        joint_on_screen=on,
        rotations=hand_array(sub, "global_orient"),
    )
    if box_scale is not None:
        hands.box = _boxes(hands, sub, box_scale, joints_box)
    return hands


def _boxes(hands: ResolvedHands, sub: pa.Table, scale: float, joints_box: bool) -> np.ndarray:
    """Matching boxes from the vertices column, converted to float64 a chunk at a time; with
    `joints_box`, a table none of whose rows has vertices is boxed by its projected joints."""
    col = sub.column("vertices").combine_chunks()
    valid = np.asarray(col.is_valid(), dtype=bool)
    if joints_box and len(valid) and not valid.any():
        hands.box_source = "joints"
        return projected_boxes(hands.joints, hands.K, scale)
    if not valid.all():
        i = int(np.flatnonzero(~valid)[0])
        also = " (or none of the rows: a joints-only method is matched by its joints)" if joints_box else ""
        raise TableError(
            f"{hands.label(i)}: column 'vertices' is null; matching needs the 778 mesh vertices of every row{also}"
        )
    flat = np.asarray(col.flatten().to_numpy(zero_copy_only=False)).reshape(-1, NUM_VERTICES, 3)
    boxes = np.empty((len(flat), 4))
    for start in range(0, len(flat), _BOX_CHUNK):
        stop = start + _BOX_CHUNK
        boxes[start:stop] = projected_boxes(flat[start:stop].astype(np.float64), hands.K[start:stop], scale)
    return boxes


# --------------------------------------------------------------------------- matching


def match_hands(gt_key: np.ndarray, gt_box: np.ndarray, pred_key: np.ndarray, pred_box: np.ndarray):
    """Greedy per-frame IoU matching (docs/evaluation.md, matching).

    Why one sort replaces the per-frame loop: a pair needs the same side and ground truth has at
    most one row per (segment, frame, side), so each prediction has at most one candidate pair.
    In the greedy pass (IoU descending, ties by prediction row, then side) a prediction is thus
    never taken before its own pair comes up, and a pair is accepted exactly when it is the
    first one of its ground truth in that order — its best-IoU, lowest-row candidate.

    Args:
        gt_key: [G] ids of (segment, frame, side), unique.
        gt_box: [G, 4] ground-truth boxes, already scaled.
        pred_key: [P] ids of the predictions, indexed in table-row order.
        pred_box: [P, 4] prediction boxes.

    Returns:
        gt_match [G] (matched prediction index or -1) and gt_iou [G] (0 where unmatched).
    """
    gt_match, gt_iou = np.full(len(gt_key), -1, np.int64), np.zeros(len(gt_key))
    if len(gt_key) == 0 or len(pred_key) == 0:
        return gt_match, gt_iou
    order = np.argsort(gt_key, kind="stable")
    pos = np.minimum(np.searchsorted(gt_key[order], pred_key), len(gt_key) - 1)
    cand_pred = np.flatnonzero(gt_key[order][pos] == pred_key)
    cand_gt = order[pos[cand_pred]]
    iou = box_iou(pred_box[cand_pred], gt_box[cand_gt])
    ok = iou > IOU_THRESHOLD
    cand_pred, cand_gt, iou = cand_pred[ok], cand_gt[ok], iou[ok]
    o = np.lexsort((cand_pred, -iou, cand_gt))  # by ground truth, then IoU desc, then row
    first = np.ones(len(o), bool)
    first[1:] = cand_gt[o][1:] != cand_gt[o][:-1]
    win = o[first]
    gt_match[cand_gt[win]], gt_iou[cand_gt[win]] = cand_pred[win], iou[win]
    return gt_match, gt_iou


@dataclass
class _Detection:
    cams: ResolvedCameras
    gt: ResolvedHands
    pred: ResolvedHands
    gt_match: np.ndarray  # [G] prediction index or -1
    gt_iou: np.ndarray  # [G]
    tp: np.ndarray  # [G] bool
    fn: np.ndarray  # [G] bool
    fp: np.ndarray  # [P] bool


def validated_cameras_and_gt(ground_truth: pa.Table, cameras: pa.Table) -> tuple[ResolvedCameras, ResolvedHands]:
    """The cameras and the ground-truth hands, validated and resolved against each other."""
    cams = _resolve_cameras(cameras)
    validate_hands(ground_truth, "ground truth", cameras=cameras, ground_truth=True)
    rows = np.arange(ground_truth.num_rows, dtype=np.int64)
    return cams, resolve_hands(ground_truth, cams, rows, "ground truth", GT_BOX_SCALE)


def kept_prediction_rows(predictions: pa.Table, cameras: pa.Table, where: str) -> np.ndarray:
    """Rows of a validated predictions table whose score passes SCORE_THRESHOLD (a NaN score does not)."""
    validate_hands(predictions, where, cameras=cameras)
    score = np.asarray(predictions.column("score").to_numpy(zero_copy_only=False), dtype=np.float64)
    return np.flatnonzero(score > SCORE_THRESHOLD)  # a NaN score compares False: dropped


def detect(
    cams: ResolvedCameras, gt: ResolvedHands, predictions: pa.Table, cameras: pa.Table, where: str
) -> _Detection:
    """Match the kept predictions to the ground truth: true positives, misses and false positives."""
    pred = resolve_hands(predictions, cams, kept_prediction_rows(predictions, cameras, where), where, 1.0, True)
    gt_match, gt_iou = match_hands(gt.key, gt.box, pred.key, pred.box)
    matched = np.zeros(len(pred.key), bool)
    matched[gt_match[gt_match >= 0]] = True  # includes predictions consumed by off-screen GT
    return _Detection(
        cams,
        gt,
        pred,
        gt_match,
        gt_iou,
        tp=gt.on_screen & (gt_match >= 0),
        fn=gt.on_screen & (gt_match < 0),
        fp=~matched & pred.on_screen,
    )


def detection_scores(tp: int, fn: int, fp: int) -> dict:
    """Recall, precision and F1 (0 where undefined) from the detection counts, with the counts."""
    recall = tp / (tp + fn) if tp + fn else 0.0
    precision = tp / (tp + fp) if tp + fp else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
    return {"recall": recall, "precision": precision, "f1": f1, "tp": tp, "fn": fn, "fp": fp}


def per_side_scores(det: _Detection) -> dict:
    """`detection_scores` of each side ({"left": ..., "right": ...})."""
    out = {}
    for code, side in enumerate(SIDES):
        out[side] = detection_scores(
            int((det.tp & (det.gt.side == code)).sum()),
            int((det.fn & (det.gt.side == code)).sum()),
            int((det.fp & (det.pred.side == code)).sum()),
        )
    return out


# --------------------------------------------------------------------------- per-sample errors


def pair_errors(pred_joints, pred_orient, gt_joints, gt_orient, K, size) -> dict:
    """Errors of predicted hands against their ground truth, per sample.

    Args:
        pred_joints: [N, 21, 3] predicted, camera frame (m).
        pred_orient: [N, 3, 3] predicted wrist rotations; None (a joints-only method): "go" is NaN.
        gt_joints: [N, 21, 3] ground truth, camera frame (m).
        gt_orient: [N, 3, 3] ground-truth wrist rotations.
        K: [N, 4] (fx, fy, cx, cy).
        size: [N, 2] (width, height).

    Returns:
        {"mpjpe", "pa_mpjpe" (mm), "go" (deg), "ct" (m), "epe_sum" (px), "epe_count"}, [N] each.
    """
    p_hat, p_star = root_relative(pred_joints), root_relative(gt_joints)
    pix, mask = joint_pixel_errors(pred_joints, gt_joints, K, size)
    return {
        "mpjpe": mean_joint_distance(p_hat, p_star) * 1000.0,
        "pa_mpjpe": mean_joint_distance(procrustes_align(p_hat, p_star), p_star) * 1000.0,
        "go": np.degrees(geodesic_distance(pred_orient, gt_orient))
        if pred_orient is not None
        else np.full(len(p_hat), np.nan),
        "ct": np.linalg.norm(pred_joints[:, 0] - gt_joints[:, 0], axis=-1),
        "epe_sum": (pix * mask).sum(axis=1),
        "epe_count": mask.sum(axis=1),
    }


def _canonical_joints(hand_models: Mapping, side: str) -> np.ndarray:
    model = hand_models.get(side) if isinstance(hand_models, Mapping) else None
    if model is None:
        raise ValueError(f"hand_models needs a {side!r} entry with canonical_joints() for the FN placeholder")
    c = np.asarray(model.canonical_joints(), dtype=np.float64)
    if c.shape != (NUM_JOINTS, 3) or not np.isfinite(c).all():
        raise ValueError(f"hand_models[{side!r}].canonical_joints() must be a finite [21, 3] array, got {c.shape}")
    return c - c[:1]  # root-relative by contract; re-anchoring is a no-op then and safe otherwise


def _placeholder_errors(gt: ResolvedHands, idx: np.ndarray, gt_orient: np.ndarray, hand_models: Mapping) -> dict:
    """Errors charged to missed hands: the flat, mean-shape hand of their side at the camera origin.

    MPJPE and PA-MPJPE both charge the raw canonical MPJPE (no Procrustes, which would make a
    miss nearly free), GO charges geodesic(I, R*), CT the wrist distance ‖J*₀‖, EPE d_img per
    on-screen ground-truth joint.
    """
    canon = np.stack([_canonical_joints(hand_models, s) for s in SIDES])[gt.side[idx]]  # [N, 21, 3]
    raw = mean_joint_distance(canon, root_relative(gt.joints[idx])) * 1000.0
    count = gt.joint_on_screen[idx].sum(axis=1)
    return {
        "mpjpe": raw,
        "pa_mpjpe": raw.copy(),
        "go": np.degrees(geodesic_distance(np.tile(np.eye(3), (len(idx), 1, 1)), gt_orient)),
        "ct": np.linalg.norm(gt.joints[idx, 0], axis=-1),
        "epe_sum": np.hypot(gt.size[idx, 0], gt.size[idx, 1]) * count,
        "epe_count": count,
    }


def jitter_samples(segment, side, frame, joints) -> np.ndarray:
    """Per interior frame of every TP run: mean over joints of ‖J_{t+1} − 2J_t + J_{t−1}‖ (m).

    A run is a maximal stretch of consecutive frames of one (segment, side); a run of length L
    yields L − 2 samples, so runs shorter than 3 yield none and the mean of all samples is the
    (L − 2)-weighted mean.

    Args:
        segment: [N] segment index of each TP sample.
        side: [N] side code (0 left, 1 right).
        frame: [N] frame within the segment.
        joints: [N, 21, 3] predicted camera-frame joints (m).

    Returns:
        [M] jitter samples (m/frame²), M = Σ_runs (L − 2).
    """
    order = np.lexsort((frame, side, segment))
    s, d, f, j = segment[order], side[order], frame[order], joints[order]
    if len(f) < 3:
        return np.zeros(0)
    new_run = np.ones(len(f), bool)
    new_run[1:] = (s[1:] != s[:-1]) | (d[1:] != d[:-1]) | (f[1:] != f[:-1] + 1)
    run = np.cumsum(new_run)
    interior = (run[:-2] == run[1:-1]) & (run[1:-1] == run[2:])  # triples (t−1, t, t+1) in one run
    acc = j[2:] - 2 * j[1:-1] + j[:-2]
    return np.linalg.norm(acc[interior], axis=-1).mean(axis=-1)


# --------------------------------------------------------------------------- evaluation


@dataclass
class EvaluationDetails:
    """Per-sample detail behind the corpus metrics, for plots and inspection.

    samples: one row per on-screen ground-truth hand — segment_id, frame, side, status ("tp" or
      "fn"), gt_row, pred_row (-1 for FN), iou, mpjpe (mm), pa_mpjpe (mm), go (deg), ct (m),
      epe (px, mean over its on-screen joints), visible_fraction (on-screen joints / 21).
      FN rows carry their placeholder errors.
    frames: one row per (segment, frame, side) of every camera segment — segment_id, frame, side,
      gt_on_screen, tp, fn (0/1), fp (count of on-screen unmatched predictions).
    """

    samples: pa.Table
    frames: pa.Table


def mean_or_none(total: float, count: int) -> float | None:
    """`total / count`, or None when nothing was counted."""
    return float(total / count) if count else None


def evaluate_details(ground_truth: pa.Table, predictions: pa.Table, cameras: pa.Table, hand_models: Mapping):
    """Score a predictions `hands` table.

    Args:
        ground_truth: `hands` table of the ground truth.
        predictions: `hands` table of one method.
        cameras: `cameras` table of the segments both refer to.
        hand_models: {"left": m, "right": m}, m.canonical_joints() → [21, 3] root-relative flat hand.

    Returns:
        The metrics dict (the outputs listed in docs/evaluation.md) and the `EvaluationDetails`.

    Raises:
        cache_schema.tables.TableError: a table breaks its contract.
    """
    # 1-3. resolve, on-screen flags, boxes, matching
    cams, gt = validated_cameras_and_gt(ground_truth, cameras)
    det = detect(cams, gt, predictions, cameras, "predictions")
    pred = det.pred
    tp_idx, fn_idx = np.flatnonzero(det.tp), np.flatnonzero(det.fn)
    tp_pred = det.gt_match[tp_idx]

    # 4. per-sample errors: TPs against their match, FNs against the canonical placeholder
    oriented = pred.predicts_orientation()  # else a joints-only method: GO-p not available
    errs_tp = pair_errors(
        pred.joints[tp_pred],
        pred.orient(tp_pred, "GO-p needs the predicted wrist rotation of every TP") if oriented else None,
        gt.joints[tp_idx],
        gt.orient(tp_idx, "GO-p needs the wrist rotation of every on-screen ground-truth hand"),
        gt.K[tp_idx],
        gt.size[tp_idx],
    )
    errs_fn = _placeholder_errors(
        gt, fn_idx, gt.orient(fn_idx, "GO-p needs the wrist rotation of every on-screen ground-truth hand"), hand_models
    )

    # 5. aggregation
    n_tp, n_fn, n_fp = len(tp_idx), len(fn_idx), int(det.fp.sum())
    n = n_tp + n_fn
    metrics = detection_scores(n_tp, n_fn, n_fp)
    frame_of_gt, frame_of_pred = gt.key // 2, pred.key // 2
    has_gt = np.bincount(frame_of_gt[gt.on_screen], minlength=cams.total_frames) > 0
    errors = np.bincount(frame_of_gt[det.fn], minlength=cams.total_frames) + np.bincount(
        frame_of_pred[det.fp], minlength=cams.total_frames
    )
    frames = int(has_gt.sum())
    metrics["frames"] = frames
    metrics["facc"] = mean_or_none(int((has_gt & (errors == 0)).sum()), frames)
    for name in ("mpjpe", "pa_mpjpe", "go", "ct"):
        metrics[f"{name}_p"] = mean_or_none(errs_tp[name].sum() + errs_fn[name].sum(), n)
    metrics["unavailable"] = {} if oriented else {"go_p": NEEDS_BEYOND_JOINTS["go_p"]}
    for name in metrics["unavailable"]:
        metrics[name] = None
    metrics["matching_box"] = pred.box_source
    metrics["epe_p"] = mean_or_none(
        errs_tp["epe_sum"].sum() + errs_fn["epe_sum"].sum(),
        int(errs_tp["epe_count"].sum() + errs_fn["epe_count"].sum()),
    )
    jit = jitter_samples(gt.segment[tp_idx], gt.side[tp_idx], gt.frame[tp_idx], pred.joints[tp_pred])
    metrics["jitter"] = mean_or_none(jit.sum() * 1000.0, len(jit))
    metrics["per_side"] = per_side_scores(det)
    return metrics, _details(det, tp_idx, fn_idx, errs_tp, errs_fn)


def evaluate(ground_truth: pa.Table, predictions: pa.Table, cameras: pa.Table, hand_models: Mapping) -> dict:
    """The metrics dict of `evaluate_details` (the outputs listed in docs/evaluation.md)."""
    return evaluate_details(ground_truth, predictions, cameras, hand_models)[0]


def _details(det: _Detection, tp_idx, fn_idx, errs_tp, errs_fn) -> EvaluationDetails:
    gt, cams = det.gt, det.cams
    idx = np.concatenate([tp_idx, fn_idx])
    order = np.argsort(gt.key[idx], kind="stable")
    idx = idx[order]

    def cat(name):
        return np.concatenate([errs_tp[name], errs_fn[name]])[order]

    epe_count = cat("epe_count")
    pred_row = np.full(len(idx), -1, np.int64)
    pred_row[: len(tp_idx)] = det.pred.row[det.gt_match[tp_idx]]
    samples = pa.table(
        {
            "segment_id": cams.segment_ids.take(pa.array(gt.segment[idx])),
            "frame": pa.array(gt.frame[idx], pa.int32()),
            "side": pa.array(np.asarray(SIDES, dtype=object)[gt.side[idx]].tolist(), pa.string()),
            "status": pa.array(["tp"] * len(tp_idx) + ["fn"] * len(fn_idx), pa.string()).take(pa.array(order)),
            "gt_row": pa.array(gt.row[idx]),
            "pred_row": pa.array(pred_row[order]),
            "iou": pa.array(det.gt_iou[idx]),
            **{name: pa.array(cat(name)) for name in ("mpjpe", "pa_mpjpe", "go", "ct")},
            "epe": pa.array(cat("epe_sum") / np.maximum(epe_count, 1)),
            "visible_fraction": pa.array(gt.joint_on_screen[idx].sum(axis=1) / NUM_JOINTS),
        }
    )
    n_keys = 2 * cams.total_frames

    def count(keys):
        return np.bincount(keys, minlength=n_keys)

    key = np.arange(n_keys)
    segment = np.searchsorted(cams.first_frame, key // 2, side="right") - 1
    frames = pa.table(
        {
            "segment_id": cams.segment_ids.take(pa.array(segment)),
            "frame": pa.array(key // 2 - cams.first_frame[segment], pa.int32()),
            "side": pa.array(np.asarray(SIDES, dtype=object)[key % 2].tolist(), pa.string()),
            "gt_on_screen": pa.array(count(gt.key[gt.on_screen]) > 0),
            "tp": pa.array(count(gt.key[det.tp]).astype(np.int32)),
            "fn": pa.array(count(gt.key[det.fn]).astype(np.int32)),
            "fp": pa.array(count(det.pred.key[det.fp]).astype(np.int32)),
        }
    )
    return EvaluationDetails(samples=samples, frames=frames)


def metrics_to_jsonable(value):
    """Plain Python types (numpy scalars → int/float, NaN → None) for json.dump; a metric a
    method cannot be scored on (its dict's `unavailable`) becomes the words NOT_AVAILABLE."""
    if isinstance(value, Mapping):
        out = {str(k): metrics_to_jsonable(v) for k, v in value.items()}
        for name in value.get("unavailable") or {}:
            out[str(name)] = NOT_AVAILABLE
        return out
    if isinstance(value, (list, tuple)):
        return [metrics_to_jsonable(v) for v in value]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return None if not np.isfinite(value) else float(value)
    return value
