"""Comparing several methods: per-side F1 and the pairwise comparison on co-predicted hands.

Same scene and helpers as tests/test_metrics.py (one camera W=100, H=80, fx=fy=100, cx=50, cy=40).
"""

from __future__ import annotations

import numpy as np
import pytest
from test_metrics import CANON, cameras, hand_at, row, table

from vidihand.evaluation import comparison as C


def test_co_predicted_comparison_pairs_by_identity_without_iou_gate():
    flat = hand_at(50.0, 40.0)[0]
    flat[:, 2] = 1.0  # a planar hand at z = 1 m: a 0.4 m shift in x moves every joint 40 px
    far_v = hand_at(90.0, 40.0)[1]  # fails the IoU gate but still pairs by identity
    far_j = flat + np.array([0.4, 0.0, 0.0])
    gt = [row(f, "left", joints=flat) for f in range(3)] + [row(0, "right", u=160)]  # right hand off screen
    a = [row(0, "left", joints=far_j, verts=far_v), row(1, "left", joints=flat), row(0, "right", u=160)]
    b = [
        row(0, "left", joints=flat),
        row(1, "left", joints=flat),
        row(2, "left", joints=flat),
        row(1, "left", score=0.4, joints=far_j, verts=far_v),
    ]  # a dropped row
    out = C.co_predicted_comparison(table(gt), {"A": table(a), "B": table(b)}, cameras(), reference="B")
    assert len(out) == 1 and (out[0]["a"], out[0]["b"], out[0]["samples"]) == ("A", "B", 2)
    # A's frame-0 hand is 40 px (0.4 m) to the right: CT 0.4 m; frame 1 exact → mean 0.2.
    assert out[0]["a_metrics"]["ct"] == pytest.approx(0.2, rel=1e-5)
    assert out[0]["b_metrics"]["ct"] == pytest.approx(0.0, abs=1e-7)
    # EPE2D: A's 21 joints of frame 0 are 40 px off (all still on screen), frame 1 exact.
    assert out[0]["a_metrics"]["epe"] == pytest.approx(40.0 * 21 / 42, rel=1e-4)
    assert out[0]["a_metrics"]["mpjpe"] == pytest.approx(0.0, abs=1e-4)  # root-relative: same shape
    f1 = C.per_side_f1_table(table(gt), {"A": table(a), "B": table(b)}, cameras())
    # A: left TP 1 (frame 1), FN 2, FP 1 (the far hand) → P 0.5, R 1/3, F1 0.4; right: no GT on screen.
    assert f1["A"]["left"] == pytest.approx(0.4) and f1["A"]["right"] == 0.0 and f1["A"]["total"] == pytest.approx(0.4)
    assert f1["B"] == {"left": 1.0, "right": 0.0, "total": 1.0}


def test_compare_methods_bundles_metrics_per_side_f1_and_pairs():
    gt = [row(f, "left") for f in range(3)]
    preds = {"A": table([row(0, "left"), row(1, "left")]), "B": table(gt), "C": table([row(2, "left")])}
    out = C.compare_methods(table(gt), preds, cameras(), CANON)
    assert [out["metrics"][n]["tp"] for n in "ABC"] == [2, 3, 1]
    assert out["per_side_f1"] == C.per_side_f1_table(table(gt), preds, cameras())
    assert out["per_side_f1"]["A"] == {"left": 0.8, "right": 0.0, "total": 0.8}  # P 1, R 2/3
    assert [(p["a"], p["b"], p["samples"]) for p in out["co_predicted"]] == [
        ("A", "B", 2),
        ("A", "C", 0),
        ("B", "C", 1),
    ]
    assert out["co_predicted"][1]["a_metrics"]["mpjpe"] is None  # no shared sample: null, not 0
