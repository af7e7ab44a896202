"""World-frame metrics (vidihand/evaluation/world.py): the Umeyama fit, W-MPJPE and WA-MPJPE on
designed windows, and both through the protocol's matching on small tables."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
import torch
from helpers import cameras

from cache_schema import tables
from vidihand.evaluation.metrics import evaluate_details
from vidihand.evaluation.world import (
    apply_similarity,
    first_two_frames_aligned,
    similarity_fit,
    to_world,
    whole_window_aligned,
    window_errors,
    world_metrics,
)
from vidihand.hands.geometry import axis_angle_to_matrix
from vidihand.hands.mano import load_hand_models
from vidihand.hands.synthetic import write_synthetic_mano


def random_similarity(rng) -> tuple[float, np.ndarray, np.ndarray]:
    return float(rng.uniform(0.5, 2.0)), axis_angle_to_matrix(rng.normal(size=3)), rng.normal(scale=2.0, size=3)


def hand_track(rng, frames: int) -> np.ndarray:
    """[F, 21, 3] a hand-sized cloud of 21 joints moving and turning through a world, metres."""
    base = rng.normal(scale=0.04, size=(21, 3))
    turn = axis_angle_to_matrix(np.linspace(0, 1, frames)[:, None] * rng.normal(scale=0.8, size=3))
    path = np.cumsum(rng.normal(scale=0.02, size=(frames, 3)), axis=0) + [0.3, -1.2, 0.5]
    return np.einsum("fij,kj->fki", turn, base) + path[:, None]


def test_similarity_fit_recovers_a_known_similarity_and_never_reflects():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(42, 3))
    s, R, t = random_similarity(rng)
    fit = similarity_fit(src, apply_similarity(s, R, t, src))
    assert fit[0] == pytest.approx(s, rel=1e-12)
    np.testing.assert_allclose(fit[1], R, atol=1e-12)
    np.testing.assert_allclose(fit[2], t, atol=1e-12)
    # A mirrored target: the best rotation, not the reflection (det +1).
    mirrored = src * [1.0, 1.0, -1.0]
    _, R_m, _ = similarity_fit(src, mirrored)
    assert np.linalg.det(R_m) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(R_m @ R_m.T, np.eye(3), atol=1e-12)
    # No spread to scale: the scale stays 1, the points land on the target's centroid.
    s0, _, t0 = similarity_fit(np.zeros((3, 3)), np.ones((3, 3)))
    assert s0 == 1.0 and t0 == pytest.approx([1.0, 1.0, 1.0])


def test_a_prediction_that_is_the_truth_under_one_similarity_scores_zero():
    """Another world (rotated, shifted, scaled): both metrics are 0 (< 1e-6 mm)."""
    rng = np.random.default_rng(1)
    gt = hand_track(rng, 20)
    s, R, t = random_similarity(rng)
    pred = apply_similarity(1 / s, R.T, -(R.T @ t) / s, gt)  # the inverse similarity of gt
    w, wa = window_errors(np.zeros(20, np.int64), np.arange(20), pred, gt)
    assert w.max() * 1000 < 1e-6 and wa.max() * 1000 < 1e-6


def test_an_offset_after_the_first_two_frames_is_w_mpjpe_and_only_partly_wa_mpjpe():
    """Frames 0-1 exact, frames ≥ 2 shifted by d: the first-two fit is the identity, so W-MPJPE is
    |d| on every later frame and 0 on the first two; the whole-window fit moves towards the shift,
    so WA-MPJPE is smaller. The same shift on every frame (another world origin) costs neither."""
    rng = np.random.default_rng(2)
    F, d = 12, np.array([0.03, -0.04, 0.0])  # |d| = 5 cm
    gt = hand_track(rng, F)
    pred = gt.copy()
    pred[2:] += d
    w, wa = window_errors(np.zeros(F, np.int64), np.arange(F), pred, gt)
    np.testing.assert_allclose(w[:2], 0.0, atol=1e-12)
    np.testing.assert_allclose(w[2:], 0.05, rtol=1e-9)
    assert w.mean() == pytest.approx(0.05 * (F - 2) / F, rel=1e-9)
    assert 0 < wa.mean() < 0.5 * w.mean()
    w_all, wa_all = window_errors(np.zeros(F, np.int64), np.arange(F), gt + d, gt)
    assert w_all.max() < 1e-12 and wa_all.max() < 1e-12


def test_w_mpjpe_is_at_least_wa_mpjpe_on_random_windows():
    """WA's similarity minimises the window's squared error, so its RMS can only be lower; on noisy
    random predictions the mean distance is lower too."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        F = int(rng.integers(2, 40))
        gt = hand_track(rng, F)
        pred = apply_similarity(*random_similarity(rng), gt + rng.normal(scale=0.02, size=gt.shape))
        frames = np.arange(F)
        w_pts = np.linalg.norm(first_two_frames_aligned(pred, gt) - gt, axis=-1)
        wa_pts = np.linalg.norm(whole_window_aligned(pred, gt) - gt, axis=-1)
        assert (wa_pts**2).mean() <= (w_pts**2).mean() + 1e-15
        w, wa = window_errors(np.zeros(F, np.int64), frames, pred, gt)
        assert w.mean() >= wa.mean()


def test_windows_are_fitted_apart_on_their_own_first_two_present_frames():
    """Two windows in one call, samples shuffled: a hand absent from frames 0-4 is fitted on frames
    5 and 6 (its first two present ones), whatever the order of the rows; a window of one sample is
    left out (NaN)."""
    rng = np.random.default_rng(4)
    gt_a, gt_b = hand_track(rng, 10), hand_track(rng, 6)
    pred_a = gt_a.copy()
    pred_a[2:] += [0.0, 0.0, 0.02]  # window a: frames 5..14, shifted from its third frame on
    s, R, t = random_similarity(rng)
    pred_b = apply_similarity(s, R, t, gt_b)  # window b: frames 0..5 in another world
    window = np.r_[np.zeros(10, np.int64), np.ones(6, np.int64), [2]]
    frame = np.r_[np.arange(5, 15), np.arange(6), [3]]
    pred = np.concatenate([pred_a, pred_b, gt_b[:1] + 1.0])
    gt = np.concatenate([gt_a, gt_b, gt_b[:1]])
    order = rng.permutation(len(window))
    w, wa = window_errors(window[order], frame[order], pred[order], gt[order])
    back = np.argsort(order)
    w, wa = w[back], wa[back]
    np.testing.assert_allclose(w[:2], 0.0, atol=1e-12)  # frames 5 and 6: the fit
    np.testing.assert_allclose(w[2:10], 0.02, rtol=1e-9)
    assert np.abs(w[10:16]).max() < 1e-9 and np.abs(wa[10:16]).max() < 1e-9
    assert np.isnan(w[16]) and np.isnan(wa[16])


def test_to_world_applies_each_frames_pose():
    rng = np.random.default_rng(5)
    R = axis_angle_to_matrix(rng.normal(size=(4, 3)))
    t = rng.normal(size=(4, 3))
    joints = rng.normal(size=(4, 21, 3))
    want = np.stack([joints[i] @ R[i].T + t[i] for i in range(4)])
    np.testing.assert_allclose(to_world(R, t, joints), want, atol=1e-14)


# --------------------------------------------------------------------------- through the matching


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return load_hand_models(write_synthetic_mano(tmp_path_factory.mktemp("mano"), seed=0))


def _flat_hands(models, sid: str, frames, side: str, x: float, shift=None) -> dict:
    """Rows of a flat `side` hand at x, drifting away from the camera, in `frames`; `shift` {frame: d}."""
    rows = {k: [] for k in ("segment_id", "frame", "side", "joints3d", "vertices", "global_orient")}
    out = models[side](
        torch.eye(3)[None].double(), torch.eye(3).expand(1, 15, 3, 3).double(), torch.zeros(1, 10).double()
    )
    for frame in frames:
        transl = np.array([x, 0.0, 0.5 + 0.01 * frame]) + (shift or {}).get(frame, 0.0)
        rows["segment_id"].append(sid)
        rows["frame"].append(frame)
        rows["side"].append(side)
        rows["joints3d"].append(out.joints[0].numpy() + transl)
        rows["vertices"].append(out.vertices[0].numpy() + transl)
        rows["global_orient"].append(np.eye(3))
    return rows


def _table(*parts: dict) -> pa.Table:
    merged = {k: sum((p[k] for p in parts), []) for k in parts[0]}
    return tables.hands_table(**merged)


def _moving_camera(sid: str, frames: int, seed: int) -> pa.Table:
    rng = np.random.default_rng(seed)
    pose = np.tile(np.eye(4), (frames, 1, 1))
    pose[:, :3, :3] = axis_angle_to_matrix(np.linspace(0, 1, frames)[:, None] * rng.normal(size=3))
    pose[:, :3, 3] = np.cumsum(rng.normal(scale=0.05, size=(frames, 3)), axis=0)
    return tables.camera_poses_table([sid] * frames, np.arange(frames), pose)


def test_world_metrics_score_the_true_positives_of_the_matching(models):
    """Segment a: the right hand is missed in frame 4 (an FN: not scored) and the left hand shifted by
    1 cm from frame 2 on (camera-frame root-relative MPJPE 0, W-MPJPE 1 cm on those frames); the left
    hand of segment b is absent from frames 0-2 and perfect after. Segment c has no poses."""
    d = np.array([0.0, 0.01, 0.0])
    gt = _table(
        _flat_hands(models, "s/a/000000", range(8), "left", -0.08),
        _flat_hands(models, "s/a/000000", range(8), "right", 0.08),
        _flat_hands(models, "s/b/000000", range(3, 8), "left", -0.08),
        _flat_hands(models, "s/c/000000", range(8), "left", -0.08),
    )
    pred = _table(
        _flat_hands(models, "s/a/000000", range(8), "left", -0.08, {f: d for f in range(2, 8)}),
        _flat_hands(models, "s/a/000000", [0, 1, 2, 3, 5, 6, 7], "right", 0.08),
        _flat_hands(models, "s/b/000000", range(3, 8), "left", -0.08),
        _flat_hands(models, "s/c/000000", range(8), "left", -0.08, {f: d for f in range(2, 8)}),
    )
    ids = ["s/a/000000", "s/b/000000", "s/c/000000"]
    cams = cameras(ids, width=160, height=128, fx=150, num_frames=8, dataset="synthetic")
    poses = pa.concat_tables([_moving_camera("s/a/000000", 8, 0), _moving_camera("s/b/000000", 8, 1)])
    metrics, details = evaluate_details(gt, pred, cams, models)
    # Camera frame, root-relative: a shifted hand is a perfect one (and the miss of a flat hand is too).
    assert (metrics["tp"], metrics["fn"]) == (28, 1) and metrics["mpjpe_p"] < 1e-3
    world = world_metrics(details.samples, gt, pred, cams, poses)
    assert world["reason"] is None and world["window"] == "segment"
    assert world["left_out"] == {"no_pose": 8, "short_window": 0}  # segment c's 8 TPs
    assert (world["hands"], world["windows"]) == (20, 3)
    assert world["per_side"]["left"]["hands"] == 13 and world["per_side"]["right"]["hands"] == 7
    assert world["per_side"]["left"]["w_mpjpe"] == pytest.approx(10.0 * 6 / 13, rel=1e-6)
    assert world["per_side"]["right"]["w_mpjpe"] < 1e-6 and world["per_side"]["right"]["wa_mpjpe"] < 1e-6
    assert world["w_mpjpe"] == pytest.approx(10.0 * 6 / 20, rel=1e-6)
    assert 0 < world["wa_mpjpe"] < world["w_mpjpe"]
    assert world["datasets_without_poses"] == []  # one dataset, and some of its segments have poses

    none = world_metrics(details.samples, gt, pred, cams, None, "the store keeps no camera poses")
    assert none["w_mpjpe"] is None and none["wa_mpjpe"] is None
    assert none["reason"] == "the store keeps no camera poses" and none["left_out"]["no_pose"] == 28
    empty = world_metrics(details.samples, gt, pred, cams, tables.empty_camera_poses_table())
    assert empty["w_mpjpe"] is None and "carry none" in empty["reason"]
    assert empty["datasets_without_poses"] == ["synthetic"]
