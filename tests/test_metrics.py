"""Every rule of docs/evaluation.md on a case whose numbers are worked out by hand in the test.

Scene: one camera W=100, H=80, fx=fy=100, cx=50, cy=40, so d_img = sqrt(100² + 80²). A hand
`at(u, v)` has its 778 vertices split between two image points (u∓10, v∓10) at depth 1 m, so
its box is [u−10, v−10, u+10, v+10] (ground truth: 22 px wide after the 1.1 scale), and its 21
joints within ±4 px of (u, v).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers import cameras as camera_table

from cache_schema.tables import TableError, hands_table
from vidihand.evaluation import metrics as M
from vidihand.hands.mano import HandModel, load_mano_pickle
from vidihand.hands.synthetic import write_synthetic_mano

W, H, FX, CX, CY = 100, 80, 100.0, 50.0, 40.0
D_IMG = math.sqrt(W**2 + H**2)
SEG = "synthetic/seq/000000"
JOINT_PX = np.array([[(j % 5 - 2) * 2.0, (j // 5 - 2) * 2.0] for j in range(21)])  # within ±4 px
JOINT_DZ = 0.01 * (np.arange(21) % 3)  # a little depth so the hand is not planar


def cameras(num_frames=20, segments=(SEG,)):
    return camera_table(segments, width=W, height=H, fx=FX, num_frames=num_frames, start_frame=0)


def back_project(u, v, z):
    return np.stack([(np.asarray(u) - CX) / FX * z, (np.asarray(v) - CY) / FX * z, np.broadcast_to(z, np.shape(u))], -1)


def hand_at(u, v, z=1.0, half=10.0):
    """(joints [21, 3], vertices [778, 3]) of a hand centred at pixel (u, v)."""
    zj = z + JOINT_DZ
    joints = back_project(u + JOINT_PX[:, 0], v + JOINT_PX[:, 1], zj)
    corners = back_project(np.array([u - half, u + half]), np.array([v - half, v + half]), np.full(2, z))
    return joints, np.repeat(corners, 389, axis=0)


def rot_z(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])


def row(frame, side, u=50.0, v=40.0, score=1.0, seg=SEG, joints=None, verts=None, orient=None):
    j, vt = hand_at(u, v)
    return dict(
        seg=seg,
        frame=frame,
        side=side,
        score=score,
        joints=j if joints is None else joints,
        verts=vt if verts is None else verts,
        orient=np.eye(3) if orient is None else orient,
    )


def table(rows):
    return hands_table(
        segment_id=[r["seg"] for r in rows],
        frame=[r["frame"] for r in rows],
        side=[r["side"] for r in rows],
        joints3d=[r["joints"] for r in rows],
        score=[r["score"] for r in rows],
        vertices=[r["verts"] for r in rows],
        global_orient=[r["orient"] for r in rows],
    )


class Canonical:
    """Stand-in hand model: a fixed root-relative canonical hand."""

    def __init__(self, joints):
        self.joints = np.asarray(joints, dtype=np.float64)

    def canonical_joints(self):
        return self.joints


CANON = {
    side: Canonical(np.c_[np.linspace(0, 0.1 + 0.01 * k, 21), np.zeros(21), np.zeros(21)])
    for k, side in enumerate(("left", "right"))
}


def run(gt_rows, pred_rows, num_frames=20, models=CANON):
    return M.evaluate_details(table(gt_rows), table(pred_rows), cameras(num_frames), models)


def f32(x):
    return np.asarray(x, np.float32).astype(np.float64)


# --------------------------------------------------------------------------- whole-corpus rules


def test_ground_truth_scored_against_itself_is_perfect():
    rows = []
    for f in range(6):  # both hands, moving at constant velocity (zero acceleration)
        rows.append(row(f, "left", u=25 + 2 * f, orient=rot_z(30)))
        rows.append(row(f, "right", u=70 - f, v=45, orient=rot_z(-50) @ rot_z(10)))
    rows.append(row(0, "left", u=150, seg=SEG, v=40) | dict(frame=7))  # an off-screen hand
    m, details = run(rows, rows)
    assert (m["tp"], m["fn"], m["fp"], m["frames"]) == (12, 0, 0, 6)
    assert m["facc"] == m["recall"] == m["precision"] == m["f1"] == 1.0
    for side in ("left", "right"):
        assert m["per_side"][side]["f1"] == 1.0
    for key in ("mpjpe_p", "pa_mpjpe_p", "epe_p", "ct_p"):
        assert m[key] == pytest.approx(0.0, abs=1e-6), key
    # float32 storage of a rotation leaves tr(RᵀR) a few 1e-8 below 3; arccos turns that into ~0.01°.
    assert m["go_p"] == pytest.approx(0.0, abs=0.05)
    assert m["jitter"] == pytest.approx(0.0, abs=1e-4)
    assert details.samples.num_rows == 12 and set(details.samples.column("status").to_pylist()) == {"tp"}


def test_left_right_swap_is_two_misses_and_two_false_positives():
    gt = [row(0, "left", u=25), row(0, "right", u=75)]
    pred = [row(0, "right", u=25), row(0, "left", u=75)]  # same places, labels swapped
    m, _ = run(gt, pred)
    assert (m["tp"], m["fn"], m["fp"], m["frames"]) == (0, 2, 2, 1)
    assert m["facc"] == 0.0 and m["recall"] == 0.0 and m["precision"] == 0.0 and m["f1"] == 0.0
    assert m["per_side"]["left"] == dict(recall=0.0, precision=0.0, f1=0.0, tp=0, fn=1, fp=1)
    assert m["jitter"] is None  # no TP at all


def test_off_screen_ground_truth_consumes_its_match_without_counting():
    # Box x ∈ [95, 115] (partly in the image) but every GT joint at u ≥ 101: off screen.
    gt_joints, verts = hand_at(105.0, 40.0)
    pred_joints, _ = hand_at(96.0, 40.0)  # the prediction's own joints are on screen
    gt = [row(0, "left", joints=gt_joints, verts=verts)]
    pred = [row(0, "left", joints=pred_joints, verts=verts)]
    m, _ = run(gt, pred)
    assert (m["tp"], m["fn"], m["fp"], m["frames"]) == (0, 0, 0, 0)
    assert m["facc"] is None and m["mpjpe_p"] is None and m["epe_p"] is None and m["jitter"] is None
    assert m["recall"] == 0.0 and m["precision"] == 0.0 and m["f1"] == 0.0
    # Without that ground truth the same prediction is an on-screen false positive.
    m2, _ = run([row(0, "right", u=20)], pred)
    assert (m2["fn"], m2["fp"]) == (1, 1)


def test_unmatched_off_screen_prediction_is_ignored():
    gt = [row(0, "left", u=30)]
    off_joints, off_verts = hand_at(130.0, 40.0)  # all joints at u ≥ 126
    pred = [row(0, "left", u=30), row(0, "right", joints=off_joints, verts=off_verts)]
    m, _ = run(gt, pred)
    assert (m["tp"], m["fn"], m["fp"]) == (1, 0, 0)
    assert m["facc"] == 1.0 and m["precision"] == 1.0


def test_rows_with_score_at_or_below_half_are_dropped():
    gt = [row(f, "left") for f in range(4)]
    pred = [
        row(0, "left", score=0.5),
        row(1, "left", score=float("nan")),
        row(2, "left", score=0.2),
        row(3, "left", score=0.5001),
    ]
    m, details = run(gt, pred)
    assert (m["tp"], m["fn"], m["fp"]) == (1, 3, 0)
    assert m["recall"] == 0.25 and m["facc"] == 0.25
    status = dict(zip(details.samples.column("frame").to_pylist(), details.samples.column("status").to_pylist()))
    assert status == {0: "fn", 1: "fn", 2: "fn", 3: "tp"}


def test_two_predictions_of_one_side_best_iou_wins_other_is_false_positive():
    gt_joints, gt_verts = hand_at(50.0, 40.0)  # GT box after scaling: [39, 29, 61, 51], area 484
    near_j, near_v = hand_at(52.0, 40.0)  # box [42, 30, 62, 50]: inter 19·20 = 380
    far_j, far_v = hand_at(58.0, 40.0)  # box [48, 30, 68, 50]: inter 13·20 = 260
    gt = [row(0, "left", joints=gt_joints, verts=gt_verts)]
    pred = [row(0, "left", joints=far_j, verts=far_v), row(0, "left", joints=near_j, verts=near_v)]
    m, details = run(gt, pred)
    assert (m["tp"], m["fn"], m["fp"]) == (1, 0, 1)
    assert m["precision"] == 0.5 and m["recall"] == 1.0 and m["f1"] == pytest.approx(2 / 3)
    assert m["facc"] == 0.0
    assert details.samples.column("pred_row").to_pylist() == [1]
    assert details.samples.column("iou")[0].as_py() == pytest.approx(380 / (484 + 400 - 380), rel=1e-5)
    # CT of the matched prediction: the wrists differ by 2 px at z = 1 m, i.e. 0.02 m.
    assert m["ct_p"] == pytest.approx(0.02, rel=1e-5)


def test_iou_tie_goes_to_the_first_prediction_row():
    gt = [row(0, "left")]
    joints_a, verts = hand_at(50.0, 40.0)
    joints_b = joints_a + np.array([0.0, 0.0, 0.001])  # same box, different depth
    m, details = run(gt, [row(0, "left", joints=joints_b, verts=verts), row(0, "left", joints=joints_a, verts=verts)])
    assert details.samples.column("pred_row").to_pylist() == [0]
    assert m["ct_p"] == pytest.approx(0.001, rel=1e-4) and m["fp"] == 1


def test_iou_threshold_is_strict_and_boxes_are_continuous():
    a = np.array([[0.0, 0.0, 10.0, 10.0]])
    b = np.array([[0.0, 0.0, 1.0, 10.0]])  # inter 10, union 100: IoU exactly 0.1
    assert M.box_iou(a, b)[0] == 0.1
    match, _ = M.match_hands(np.array([0]), a, np.array([0]), b)
    assert match.tolist() == [-1]
    b2 = np.array([[0.0, 0.0, 1.5, 10.0]])  # IoU 0.15
    match, iou = M.match_hands(np.array([0]), a, np.array([0]), b2)
    assert match.tolist() == [0] and iou[0] == pytest.approx(0.15)
    zero = np.array([[3.0, 3.0, 3.0, 3.0]])
    assert M.box_iou(zero, zero)[0] == 0.0  # zero union gives 0, not NaN


def test_ground_truth_box_is_scaled_about_its_centre():
    _, verts = hand_at(50.0, 40.0)
    K = np.array([[FX, FX, CX, CY]])
    np.testing.assert_allclose(M.projected_boxes(verts[None], K, 1.1)[0], [39, 29, 61, 51], atol=1e-4)
    behind = np.array([[[0.001, 0.0, -1.0], [0.0, 0.0005, 0.0]]])  # z floored at 0.01 m
    np.testing.assert_allclose(M.projected_boxes(behind, K)[0], [50.0, 40.0, 60.0, 45.0])


def _reference_greedy(gt_key, gt_box, pred_key, pred_box, gt_side_order):
    """docs/evaluation.md §2 written literally: all pairs, sort, accept."""
    pairs = []
    for p in range(len(pred_key)):
        for g in range(len(gt_key)):
            if pred_key[p] == gt_key[g]:
                iou = M.box_iou(pred_box[p : p + 1], gt_box[g : g + 1])[0]
                if iou > 0.1:
                    pairs.append((-iou, p, gt_side_order[g], g))
    taken_p, match = set(), np.full(len(gt_key), -1)
    for _, p, _, g in sorted(pairs):
        if p not in taken_p and match[g] < 0:
            taken_p.add(p)
            match[g] = p
    return match


def test_vectorised_matching_equals_the_literal_greedy_loop():
    rng = np.random.default_rng(0)
    for trial in range(20):
        gt_key = rng.permutation(12)[: rng.integers(1, 12)]
        pred_key = rng.integers(0, 12, size=rng.integers(1, 30))
        lo = rng.integers(0, 20, size=(40, 2)).astype(float)  # integer corners: exact ties happen
        boxes = np.concatenate([lo, lo + rng.integers(1, 15, size=(40, 2))], 1)
        gt_box, pred_box = boxes[: len(gt_key)], boxes[-len(pred_key) :]
        got, _ = M.match_hands(gt_key, gt_box, pred_key, pred_box)
        np.testing.assert_array_equal(got, _reference_greedy(gt_key, gt_box, pred_key, pred_box, gt_key % 2))


# --------------------------------------------------------------------------- per-sample errors


def test_epe_is_clamped_at_the_image_diagonal():
    joints, verts = hand_at(50.0, 40.0)
    bad = joints.copy()
    bad[20] = [1.0, 0.0, 0.02]  # projects to u = 5050: error ≫ d_img
    m, _ = run([row(0, "left", joints=joints, verts=verts)], [row(0, "left", joints=bad, verts=verts)])
    assert m["epe_p"] == pytest.approx(D_IMG / 21, rel=1e-6)  # 20 exact joints + one clamped


def test_prediction_joints_behind_the_camera_have_their_depth_floored():
    joints, verts = hand_at(50.0, 40.0)
    gt_j = joints.copy()
    gt_j[5] = [0.1, 0.0, 1.0]  # projects to (60, 40)
    pred_j = joints.copy()
    pred_j[5] = [0.0005, 0.0, 0.0]  # z = 0 → floored to 0.01 → (55, 40): 5 px off
    pred_verts = verts.copy()
    pred_verts[0] = [0.0, 0.0, -0.5]  # a vertex behind the camera: projects to the centre (50, 40)
    m, _ = run([row(0, "left", joints=gt_j, verts=verts)], [row(0, "left", joints=pred_j, verts=pred_verts)])
    assert m["tp"] == 1
    assert m["epe_p"] == pytest.approx(5.0 / 21, rel=1e-5)
    d = f32(pred_j[5]) - f32(gt_j[5])
    assert m["mpjpe_p"] == pytest.approx(np.linalg.norm(d) * 1000 / 21, rel=1e-6)


def test_pa_mpjpe_removes_scale_and_rotation_go_and_ct_use_the_wrist():
    joints, verts = hand_at(50.0, 40.0)
    rel = joints - joints[0]
    pred = joints[0] + 0.5 * rel @ rot_z(20).T + np.array([0.03, 0.04, 0.0])  # similar hand, moved 5 cm
    m, _ = run(
        [row(0, "left", joints=joints, verts=verts, orient=rot_z(10))],
        [row(0, "left", joints=pred, verts=verts, orient=rot_z(40))],
    )
    p_hat, p_star = f32(pred) - f32(pred)[0], f32(joints) - f32(joints)[0]
    assert m["mpjpe_p"] == pytest.approx(np.linalg.norm(p_hat - p_star, axis=1).mean() * 1000, rel=1e-9)
    assert m["mpjpe_p"] > 5.0
    assert m["pa_mpjpe_p"] == pytest.approx(0.0, abs=1e-3)
    assert m["go_p"] == pytest.approx(30.0, abs=1e-3)
    assert m["ct_p"] == pytest.approx(0.05, rel=1e-5)


def test_false_negative_placeholders_and_coverage_average():
    gt_tp = row(0, "left")
    # A missed right hand: wrist at (0.1, 0.2, 0.8) m, rotated 30° about z, fingers along +x.
    joints = np.array([0.1, 0.2, 0.8]) + np.c_[np.linspace(0, 0.4, 21), np.zeros(21), np.zeros(21)]
    gt_fn = row(0, "right", joints=joints, verts=hand_at(50.0, 40.0)[1], orient=rot_z(30))
    m, details = run([gt_tp, gt_fn], [gt_tp])
    assert (m["tp"], m["fn"]) == (1, 1)
    canon = CANON["right"].canonical_joints()
    p_star = f32(joints) - f32(joints)[0]
    e_can = sum(np.linalg.norm(canon[j] - p_star[j]) for j in range(21)) / 21 * 1000
    assert m["mpjpe_p"] == pytest.approx(e_can / 2, rel=1e-9)  # the TP contributes 0
    assert m["pa_mpjpe_p"] == pytest.approx(e_can / 2, rel=1e-6)  # raw, not Procrustes-aligned
    assert m["go_p"] == pytest.approx(30.0 / 2, abs=1e-3)
    assert m["ct_p"] == pytest.approx(math.sqrt(0.1**2 + 0.2**2 + 0.8**2) / 2, rel=1e-6)
    # Joint j has x = 0.1 + 0.02·j at z = 0.8: u = 125·x + 50 < 100 ⇔ j < 15, so 15 joints on screen;
    # the TP's 21 exact joints add 0 px each.
    on = 15
    assert m["epe_p"] == pytest.approx(on * D_IMG / (21 + on), rel=1e-6)
    fn_row = details.samples.filter(details.samples.column("status").to_numpy(zero_copy_only=False) == "fn")
    assert fn_row.column("visible_fraction")[0].as_py() == pytest.approx(on / 21)
    assert fn_row.column("epe")[0].as_py() == pytest.approx(D_IMG)


def _rest_joints_by_hand(pickle_path):
    """J_regressor @ v_template plus tip vertices 745, 317, 444, 556, 673, OpenPose order, root-relative."""
    raw = load_mano_pickle(pickle_path)
    v = np.asarray(raw["v_template"], dtype=np.float64)
    j16 = np.asarray(raw["J_regressor"], dtype=np.float64) @ v
    j21 = np.concatenate([j16, v[[745, 317, 444, 556, 673]]])[
        [0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20]
    ]
    return j21 - j21[0]


def test_false_negative_placeholders_from_the_synthetic_mano_rest_joints(tmp_path):
    write_synthetic_mano(tmp_path, seed=0)
    models = {side: HandModel.from_mano(tmp_path, side) for side in ("left", "right")}
    canon_right = _rest_joints_by_hand(tmp_path / "MANO_RIGHT.pkl")
    canon_left = _rest_joints_by_hand(tmp_path / "MANO_LEFT.pkl")
    verts = hand_at(50.0, 40.0)[1]
    # Missed right hand = exactly the flat right hand, identity rotation, wrist at (0.1, 0, 0.5):
    # charged 0 mm, 0°, and ‖t*‖ = sqrt(0.26) m. Missed left hand = the *right* flat hand at
    # (−0.1, 0, 0.5) rotated 90° about z: charged the left/right rest-shape gap, 90°, sqrt(0.26) m.
    gt = [
        row(0, "right", joints=np.array([0.1, 0.0, 0.5]) + canon_right, verts=verts),
        row(0, "left", joints=np.array([-0.1, 0.0, 0.5]) + canon_right, verts=verts, orient=rot_z(90)),
    ]
    m, details = run(gt, [], models=models)
    assert (m["tp"], m["fn"]) == (0, 2)
    gap = np.linalg.norm(canon_left - canon_right, axis=1).mean() * 1000
    assert gap > 10.0  # the two sides' rest hands really differ
    s = details.samples.to_pydict()
    per_side = dict(zip(s["side"], s["mpjpe"]))
    assert per_side["right"] == pytest.approx(0.0, abs=1e-3)
    assert per_side["left"] == pytest.approx(gap, abs=1e-3)
    assert m["mpjpe_p"] == pytest.approx(gap / 2, abs=1e-3)
    assert m["pa_mpjpe_p"] == pytest.approx(gap / 2, abs=1e-3)  # raw canonical MPJPE, no Procrustes
    assert m["go_p"] == pytest.approx(45.0, abs=1e-4)
    assert m["ct_p"] == pytest.approx(math.sqrt(0.26), rel=1e-6)
    assert m["epe_p"] == pytest.approx(D_IMG)


def test_jitter_runs_are_broken_by_a_miss_and_weighted_by_length():
    gt, pred = [], []
    joints, verts = hand_at(50.0, 40.0)

    def moved(dx):
        return joints + np.array([dx, 0.0, 0.0])

    for f in range(13):
        gt.append(row(f, "left", joints=joints, verts=verts))
    for f in range(4):  # run A: frames 0–3, x = 0.001 t² → acceleration 2 mm, 2 samples
        pred.append(row(f, "left", joints=moved(0.001 * f * f), verts=verts))
    for f in range(5, 10):  # miss at 4; run B: frames 5–9, x = 0.003 t² → 6 mm, 3 samples
        pred.append(row(f, "left", joints=moved(0.003 * (f - 5) ** 2), verts=verts))
    for f, dx in ((11, 0.05), (12, -0.05)):  # miss at 10; a two-frame run contributes nothing
        pred.append(row(f, "left", joints=moved(dx), verts=verts))
    m, _ = run(gt, pred)
    assert (m["tp"], m["fn"]) == (11, 2)
    assert m["jitter"] == pytest.approx((2 * 2.0 + 3 * 6.0) / 5, rel=1e-3)  # 4.4, not (2 + 6) / 2


def test_jitter_runs_do_not_cross_segments_or_sides():
    seg_b = "synthetic/seq/000020"

    def js(dx):
        return hand_at(50.0 + dx, 40.0)[0]

    gt = [row(f, s, seg=g) for g in (SEG, seg_b) for s in ("left", "right") for f in range(2)]
    pred = [
        row(f, s, seg=g, joints=js(f * 3 + (g == seg_b) * 7))
        for g in (SEG, seg_b)
        for s in ("left", "right")
        for f in range(2)
    ]
    m, _ = M.evaluate_details(table(gt), table(pred), cameras(segments=(SEG, seg_b)), CANON)
    assert m["tp"] == 8 and m["jitter"] is None  # every run has length 2


def test_facc_counts_only_frames_with_an_on_screen_hand():
    off_j, off_v = hand_at(160.0, 40.0)
    gt = [row(0, "left"), row(1, "left", joints=off_j, verts=off_v)]
    pred = [row(0, "left"), row(2, "right", u=20)]  # an FP in frame 2, which has no ground truth
    m, details = run(gt, pred)
    assert (m["frames"], m["facc"], m["fp"], m["precision"]) == (1, 1.0, 1, 0.5)
    frames = details.frames.to_pydict()
    assert len(frames["frame"]) == 2 * 20
    i = [k for k in range(40) if frames["frame"][k] == 2 and frames["side"][k] == "right"][0]
    assert frames["fp"][i] == 1 and frames["gt_on_screen"][i] is False
    j = [k for k in range(40) if frames["frame"][k] == 0 and frames["side"][k] == "left"][0]
    assert (frames["tp"][j], frames["fn"][j], frames["gt_on_screen"][j]) == (1, 0, True)


def test_no_predictions_at_all():
    m, _ = run([row(0, "left"), row(1, "right")], [])
    assert (m["tp"], m["fn"], m["fp"], m["recall"], m["precision"], m["f1"], m["facc"]) == (0, 2, 0, 0.0, 0.0, 0.0, 0.0)
    assert m["epe_p"] == pytest.approx(D_IMG) and m["jitter"] is None


def test_no_ground_truth_at_all():
    m, details = run([], [row(0, "left"), row(3, "right", u=20)])
    assert (m["tp"], m["fn"], m["fp"], m["frames"]) == (0, 0, 2, 0)
    assert m["precision"] == 0.0 and m["facc"] is None and m["mpjpe_p"] is None and m["epe_p"] is None
    assert details.samples.num_rows == 0 and sum(details.frames.column("fp").to_pylist()) == 2


# --------------------------------------------------------------------------- input contract


def test_bad_tables_raise_table_error():
    ok = [row(0, "left")]
    with pytest.raises(TableError, match="duplicate ground-truth"):
        run([row(0, "left"), row(0, "left")], ok)
    with pytest.raises(TableError, match="not in the cameras"):
        run(ok, [row(0, "left", seg="synthetic/other/000000")])
    with pytest.raises(TableError, match="outside"):
        run(ok, [row(20, "left")])
    no_verts = table(ok)
    no_verts = no_verts.set_column(
        no_verts.schema.get_field_index("vertices"),
        "vertices",
        hands_table([SEG], [0], ["left"], [hand_at(50, 40)[0]]).column("vertices"),
    )
    with pytest.raises(TableError, match="'vertices' is null; matching needs the 778 mesh vertices of every row$"):
        M.evaluate(no_verts, table(ok), cameras(), CANON)  # the ground truth's mesh (a method's: joints-only test)
    low = no_verts.set_column(
        no_verts.schema.get_field_index("score"), "score", table([row(0, "left", score=0.3)]).column("score")
    )
    assert M.evaluate(table(ok), low, cameras(), CANON)["fn"] == 1  # a dropped row needs no vertices
    with pytest.raises(ValueError, match="'right'"):
        run(ok, [], models={"left": CANON["left"]})


def test_metrics_serialise_to_plain_json():
    import json

    m, _ = run([row(0, "left")], [])
    text = json.dumps(M.metrics_to_jsonable(m))
    back = json.loads(text)
    assert back["jitter"] is None and back["fn"] == 1 and back["per_side"]["left"]["fn"] == 1
    assert set(M.METRIC_KEYS) <= set(back)


def test_a_joints_only_method_gets_every_metric_but_go_from_its_joints():
    """A prediction table without vertices or rotations (a joints-only method): the eight metrics
    that read joints equal those of the full table (same rows, same joints, a TP/FN/FP mix with
    runs for jitter), GO-p is "not available for this method" (never a number), matched by joints."""
    import pyarrow as pa

    rng = np.random.default_rng(3)
    wide = JOINT_PX * 2  # ±8 px: the joints' box overlaps the 22 px ground-truth box well (IoU 0.5)

    def hand(u, v, frame, side, noise=0.0, orient=None):
        joints = back_project(u + wide[:, 0], v + wide[:, 1], 1.0 + JOINT_DZ) + rng.normal(0, noise, (21, 3))
        return row(frame, side, u, v, joints=joints, orient=orient)

    gt, pred = [], []
    for f in range(12):
        gt += [hand(30, 40, f, "left"), hand(70, 40, f, "right")]
        if f != 5:  # a miss breaks the left run
            pred.append(hand(30 + 0.5 * f, 40, f, "left", noise=0.004, orient=rot_z(3 * f)))
        pred.append(hand(70, 41, f, "right", noise=0.002, orient=rot_z(-f)))
    pred.append(hand(50, 20, 3, "left", orient=rot_z(10)))  # a false positive
    full = table(pred)
    nulls = {name: pa.nulls(full.num_rows, full.schema.field(name).type) for name in ("vertices", "global_orient")}
    joints_only = full
    for name, column in nulls.items():
        joints_only = joints_only.set_column(full.schema.get_field_index(name), full.schema.field(name), column)
    a = M.evaluate(table(gt), full, cameras(12), CANON)
    b = M.evaluate(table(gt), joints_only, cameras(12), CANON)
    assert (
        (a["tp"], a["fn"], a["fp"]) == (23, 1, 1) and a["matching_box"] == "vertices" and b["matching_box"] == "joints"
    )
    for key in M.METRIC_KEYS:
        if key in M.NEEDS_BEYOND_JOINTS:
            assert b[key] is None and key in b["unavailable"] and a[key] > 0
        else:
            assert b[key] == pytest.approx(a[key], rel=1e-12), key
    assert set(b["unavailable"]) == {"go_p"} and a["unavailable"] == {}
    assert b["per_side"] == a["per_side"] and a["jitter"] > 0 and a["mpjpe_p"] > 0
    body = M.metrics_to_jsonable(b)
    assert body["go_p"] == "not available for this method" and body["mpjpe_p"] == pytest.approx(a["mpjpe_p"])
    # Some rows with a mesh and some without: an error naming the first bare row
    mixed = full.set_column(
        full.schema.get_field_index("vertices"), "vertices", [[None] + full["vertices"].to_pylist()[1:]]
    )
    with pytest.raises(TableError, match=r"row 0 .*'vertices' is null.*or none of the rows"):
        M.evaluate(table(gt), mixed, cameras(12), CANON)
