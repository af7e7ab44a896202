"""Comparing several methods on one ground truth: per-side detection F1 and the pairwise
comparison on co-predicted hands (the paper's supplementary "Per-Side Hand Detection Analysis"
and "Pairwise Comparison on Co-Predicted Hands"; docs/evaluation.md).

Each method alone is scored by `vidihand.evaluation.metrics`, whose table resolution, matching
and per-sample errors this module reuses, so a comparison counts exactly what an evaluation does.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pyarrow as pa

from vidihand.evaluation.metrics import (
    ResolvedCameras,
    ResolvedHands,
    detect,
    detection_scores,
    evaluate,
    kept_prediction_rows,
    mean_or_none,
    pair_errors,
    per_side_scores,
    resolve_hands,
    validated_cameras_and_gt,
)

PAIRWISE_KEYS = ("mpjpe", "pa_mpjpe", "epe", "go", "ct")  # the errors of each side of a co-predicted pair


def per_side_f1_table(ground_truth: pa.Table, predictions: Mapping[str, pa.Table], cameras: pa.Table) -> dict:
    """Per-side detection F1 of N methods (paper Tab. "Per-side hand detection F1").

    Args:
        ground_truth: `hands` table of the ground truth.
        predictions: {method: `hands` table}.
        cameras: `cameras` table.

    Returns:
        {method: {"left": f1, "right": f1, "total": f1}} under the protocol's matching.
    """
    cams, gt = validated_cameras_and_gt(ground_truth, cameras)
    out = {}
    for name, table in predictions.items():
        det = detect(cams, gt, table, cameras, f"predictions of {name}")
        sides = per_side_scores(det)
        total = detection_scores(int(det.tp.sum()), int(det.fn.sum()), int(det.fp.sum()))
        out[name] = {"left": sides["left"]["f1"], "right": sides["right"]["f1"], "total": total["f1"]}
    return out


def _identity_errors(cams: ResolvedCameras, gt: ResolvedHands, table: pa.Table, cameras: pa.Table, where: str) -> dict:
    """Each on-screen GT hand against the method's same-side prediction of its frame, if any.

    Identity pairing, no spatial gate (supplementary "Pairwise Comparison on Co-Predicted Hands").
    A method with several kept rows for one (segment, frame, side) is represented by its
    highest-score row (ties: the first row) — our choice; the paper's methods emit one per side.

    Returns:
        {"has": [G] bool, error name: [G] (NaN where not paired)}.
    """
    pred = resolve_hands(table, cams, kept_prediction_rows(table, cameras, where), where, None)
    o = np.lexsort((pred.row, -pred.score, pred.key))
    first = np.ones(len(o), bool)
    first[1:] = pred.key[o][1:] != pred.key[o][:-1]
    best = o[first]  # one prediction per key, keys ascending
    has = np.zeros(len(gt.key), bool)
    pos = np.zeros(len(gt.key), np.int64)
    if len(best):
        pos = np.minimum(np.searchsorted(pred.key[best], gt.key), len(best) - 1)
        has = gt.on_screen & (pred.key[best][pos] == gt.key)
    gi = np.flatnonzero(has)
    pi = best[pos[gi]]
    errs = pair_errors(
        pred.joints[pi],
        pred.orient(pi, "GO needs the predicted wrist rotation") if pred.predicts_orientation() else None,
        gt.joints[gi],
        gt.orient(gi, "GO needs the ground-truth wrist rotation"),
        gt.K[gi],
        gt.size[gi],
    )
    out = {"has": has}
    for name, values in errs.items():
        out[name] = np.full(len(gt.key), np.nan)
        out[name][gi] = values
    return out


def _pair_summary(errs: dict, mask: np.ndarray) -> dict:
    n = int(mask.sum())
    out = {name: mean_or_none(errs[name][mask].sum(), n) for name in ("mpjpe", "pa_mpjpe", "go", "ct")}
    out["epe"] = mean_or_none(errs["epe_sum"][mask].sum(), int(errs["epe_count"][mask].sum()))
    return out


def co_predicted_comparison(
    ground_truth: pa.Table, predictions: Mapping[str, pa.Table], cameras: pa.Table, reference: str | None = None
) -> list[dict]:
    """Pairwise comparison on co-predicted hands for N methods.

    For each pair of methods (each other method against `reference`, or every unordered pair
    when it is None) both are scored on the (segment, frame, side) samples where both emit a
    kept same-side prediction and the ground-truth hand is on screen: MPJPE, PA-MPJPE (mm,
    Procrustes on TPs, no placeholder), EPE (px, per on-screen joint, clamped at d_img), GO
    (deg), CT (m, unclamped as in the paper's tables).

    Args:
        ground_truth: `hands` table of the ground truth.
        predictions: {method: `hands` table}.
        cameras: `cameras` table.
        reference: the method every other one is compared with; None compares every pair.

    Returns:
        [{"a", "b", "samples", "a_metrics": {...}, "b_metrics": {...}}] (metrics None where no sample).
    """
    cams, gt = validated_cameras_and_gt(ground_truth, cameras)
    names = list(predictions)
    if reference is not None and reference not in predictions:
        raise ValueError(f"reference method {reference!r} is not among the predictions {names}")
    errs = {n: _identity_errors(cams, gt, predictions[n], cameras, f"predictions of {n}") for n in names}
    if reference is None:
        pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
    else:
        pairs = [(n, reference) for n in names if n != reference]
    out = []
    for a, b in pairs:
        mask = errs[a]["has"] & errs[b]["has"]
        out.append(
            {
                "a": a,
                "b": b,
                "samples": int(mask.sum()),
                "a_metrics": _pair_summary(errs[a], mask),
                "b_metrics": _pair_summary(errs[b], mask),
            }
        )
    return out


def compare_methods(
    ground_truth: pa.Table,
    predictions: Mapping[str, pa.Table],
    cameras: pa.Table,
    hand_models: Mapping,
    reference: str | None = None,
) -> dict:
    """Everything the paper reports across methods.

    Args:
        ground_truth: `hands` table of the ground truth.
        predictions: {method: `hands` table}.
        cameras: `cameras` table.
        hand_models: {"left": m, "right": m} for the FN placeholder (see `metrics.evaluate_details`).
        reference: as in `co_predicted_comparison`.

    Returns:
        {"metrics": {name: evaluate(...)}, "per_side_f1": per_side_f1_table(...),
        "co_predicted": co_predicted_comparison(...)}.
    """
    metrics = {n: evaluate(ground_truth, t, cameras, hand_models) for n, t in predictions.items()}
    # Same numbers as per_side_f1_table, read off the evaluations instead of matching again.
    per_side = {
        n: {"left": m["per_side"]["left"]["f1"], "right": m["per_side"]["right"]["f1"], "total": m["f1"]}
        for n, m in metrics.items()
    }
    return {
        "metrics": metrics,
        "per_side_f1": per_side,
        "co_predicted": co_predicted_comparison(ground_truth, predictions, cameras, reference),
    }
