"""The ten decoder loss terms on hand-checked cases (paper supplementary, "Loss Functions")."""

import math

import pytest
import torch

from vidihand.decoder.losses import (
    LOSS_TERMS,
    PAPER_WEIGHTS,
    LossConfig,
    Targets,
    acc_loss,
    decoder_loss,
    joints2d_loss,
    joints3d_loss,
    orient_loss,
    pose_loss,
    reproj_loss,
    shape_con_loss,
    shape_loss,
    training_solve_mask,
    trans_loss,
    vis_loss,
)
from vidihand.decoder.model import DecoderOutput
from vidihand.hands.geometry import axis_angle_to_matrix

B, T, S, J = 1, 5, 2, 21
GRID = (4, 5)  # H_pat, W_pat -> padded frame 80 x 64 px
IMAGE_WH = (80, 64)
K = torch.tensor([[100.0, 100.0, 40.0, 32.0]], dtype=torch.float64)
DT = torch.float64


def eye(*shape):
    return torch.eye(3, dtype=DT).expand(*shape, 3, 3).clone()


def make_output(**fields):
    """A DecoderOutput with neutral predictions (identity rotations, zero everything)."""
    base = dict(
        vis_logit=torch.zeros(B, T, S, dtype=DT),
        global_orient=eye(B, T, S),
        hand_pose=eye(B, T, S, 15),
        betas=torch.zeros(B, T, S, 10, dtype=DT),
        log_depth=torch.zeros(B, T, S, dtype=DT),
        transl=torch.zeros(B, T, S, 3, dtype=DT),
        joints_rel=torch.zeros(B, T, S, J, 3, dtype=DT),
        joints3d=torch.zeros(B, T, S, J, 3, dtype=DT),
        vertices=torch.zeros(B, T, S, 778, 3, dtype=DT),
        joints2d=torch.full((B, T, S, J, 2), 0.5, dtype=DT),
        joints2d_init=torch.full((B, T, S, J, 2), 0.5, dtype=DT),
        solve_mask=torch.ones(B, T, S, J, dtype=torch.bool),
        vis_logit_latent=torch.zeros(B, 2, S, dtype=DT),
        joints2d_latent=torch.full((B, 2, S, J, 2), 0.5, dtype=DT),
        heatmap_logits=None,
        grid_hw=GRID,
        image_wh=IMAGE_WH,
    )
    base.update(fields)
    return DecoderOutput(**base)


def make_targets(presence=None, has_mano=None, **fields):
    presence = torch.ones(B, T, S, dtype=torch.bool) if presence is None else presence
    onscreen = presence[..., None].expand(B, T, S, J).clone()
    base = dict(
        presence=presence,
        joints3d=torch.zeros(B, T, S, J, 3, dtype=DT),
        joints2d=torch.full((B, T, S, J, 2), 0.5, dtype=DT),
        joints_onscreen=onscreen,
        global_orient=eye(B, T, S),
        hand_pose=eye(B, T, S, 15),
        betas=torch.zeros(B, T, S, 10, dtype=DT),
        transl=torch.zeros(B, T, S, 3, dtype=DT),
        has_mano=presence.clone() if has_mano is None else has_mano,
    )
    base.update(fields)
    return Targets(**base)


EXACT = LossConfig(geodesic_eps=0.0)  # float64 tests: no eps bias in the geodesic's value


def rot_z(angle):
    return axis_angle_to_matrix(torch.tensor([0.0, 0.0, angle], dtype=DT))


def test_paper_weights_are_the_table():
    assert PAPER_WEIGHTS == {
        "orient": 0.2,
        "pose": 0.2,
        "shape": 0.1,
        "trans": 3.0,
        "joints3d": 2.0,
        "reproj": 1.0,
        "joints2d": 2.0,
        "vis": 0.5,
        "acc": 0.3,
        "shape_con": 0.05,
    }
    assert set(LOSS_TERMS) == set(PAPER_WEIGHTS)


def test_orient_geodesic_of_known_rotation_and_mano_gate():
    go = eye(B, T, S)
    go[0, 1, 0] = rot_z(0.7)  # one hand off by 0.7 rad
    go[0, 2, 1] = rot_z(2.0)  # this one has no MANO label: must not count
    has_mano = torch.ones(B, T, S, dtype=torch.bool)
    has_mano[0, 2, 1] = False
    value = orient_loss(make_output(global_orient=go), make_targets(has_mano=has_mano), EXACT)
    assert value.item() == pytest.approx(0.7 / (T * S - 1), abs=1e-9)


def test_pose_geodesic_averages_fifteen_joints():
    hp = eye(B, T, S, 15)
    hp[0, 0, 1, 3] = rot_z(0.9)
    presence = torch.zeros(B, T, S, dtype=torch.bool)
    presence[0, 0, 1] = True  # only the hand that carries the error is valid
    value = pose_loss(make_output(hand_pose=hp), make_targets(presence=presence), EXACT)
    assert value.item() == pytest.approx(0.9 / 15, abs=1e-9)


def test_geodesic_gradient_is_finite_at_a_perfect_prediction():
    go = eye(B, T, S).float().requires_grad_()
    tg = make_targets().to(dtype=torch.float32)
    value = orient_loss(make_output(global_orient=go), tg, LossConfig())
    value.backward()
    assert torch.isfinite(go.grad).all()
    assert value.item() == pytest.approx(math.sqrt(2e-6), rel=0.05)  # the documented eps bias


def test_rotation_mse_variant_is_elementwise_mse():
    go = eye(B, T, S)
    go[0, 0, 0] = rot_z(math.pi / 2)  # R - I has four entries of magnitude 1 in the xy block
    value = orient_loss(make_output(global_orient=go), make_targets(), LossConfig(rotation_loss="mse"))
    # that hand: mean over 9 entries of (R - I)^2 = (1+1+1+1)/9; averaged over T*S hands
    assert value.item() == pytest.approx((4 / 9) / (T * S), abs=1e-9)


def test_shape_and_translation_are_squared_l2_over_valid_hands():
    betas = torch.zeros(B, T, S, 10, dtype=DT)
    betas[0, 0, 0, :2] = torch.tensor([1.0, 2.0])  # ||.||^2 = 5
    transl = torch.zeros(B, T, S, 3, dtype=DT)
    transl[0, 0, 0] = torch.tensor([0.1, 0.2, 0.2])  # ||.||^2 = 0.09
    transl[0, 3, 1] = torch.tensor([5.0, 5.0, 5.0])  # absent hand: ignored
    presence = torch.ones(B, T, S, dtype=torch.bool)
    presence[0, 3, 1] = False
    out = make_output(betas=betas, transl=transl)
    tg = make_targets(presence=presence)
    n_valid = T * S - 1
    assert shape_loss(out, tg, EXACT).item() == pytest.approx(5.0 / n_valid)
    assert trans_loss(out, tg, EXACT).item() == pytest.approx(0.09 / n_valid)


def test_translation_counts_hands_without_mano():
    transl = torch.zeros(B, T, S, 3, dtype=DT)
    transl[0, 0, 0, 2] = 0.3
    tg = make_targets(has_mano=torch.zeros(B, T, S, dtype=torch.bool))
    assert trans_loss(make_output(transl=transl), tg, EXACT).item() == pytest.approx(0.09 / (T * S))
    assert orient_loss(make_output(), tg, EXACT).item() == 0.0


def test_joints3d_l1_per_joint():
    joints = torch.zeros(B, T, S, J, 3, dtype=DT)
    joints[0, 0, 0, 5] = torch.tensor([0.01, -0.02, 0.03])  # L1 = 0.06
    value = joints3d_loss(make_output(joints3d=joints), make_targets(), EXACT)
    assert value.item() == pytest.approx(0.06 / (T * S * J))


def test_reprojection_normalised_clamped_and_counted_over_visible_joints():
    # Target: every on-screen joint projects to the image centre (u, v) = (40, 32) -> (0.5, 0.5).
    joints = torch.zeros(B, T, S, J, 3, dtype=DT)
    joints[..., 2] = 0.5  # on the optical axis at 0.5 m -> projects to (cx, cy)
    joints[0, 0, 0, 0] = torch.tensor([0.02, 0.0, 0.5])  # u = 40 + 100 * 0.04 = 44 -> dx = 4/80
    joints[0, 0, 0, 1] = torch.tensor([0.001, 0.0, 0.01])  # z clamped to 0.05: u = 40 + 2 -> 2/80
    onscreen = torch.ones(B, T, S, J, dtype=torch.bool)
    onscreen[0, 1] = False  # a frame whose joints are all off-screen: no supervision, no count
    joints[0, 1] = 7.0  # ... so even an absurd prediction there costs nothing
    tg = make_targets(joints_onscreen=onscreen)
    value = reproj_loss(make_output(joints3d=joints), tg, K, EXACT)
    count = (T - 1) * S * J
    assert value.item() == pytest.approx((4 / 80 + 2 / 80) / count, rel=1e-9)


def test_heatmap_2d_loss_uses_the_representable_range():
    tg_xy = torch.full((B, T, S, J, 2), 0.5, dtype=DT)
    tg_xy[0, 0, 0, 0] = torch.tensor([0.05, 0.5])  # x < 0.5/W_pat = 0.1: outside the token-centre hull
    pred = tg_xy.clone()
    pred[0, 0, 0, 0, 0] = 0.9  # a large error on the excluded joint ...
    pred[0, 0, 0, 1, 1] = 0.6  # ... and a 0.1 error on an included one
    tg = make_targets(joints2d=tg_xy)
    mask = training_solve_mask(tg, GRID)
    assert not mask[0, 0, 0, 0] and mask.sum() == T * S * J - 1
    value = joints2d_loss(make_output(joints2d=pred), tg, EXACT)
    assert value.item() == pytest.approx(0.1 / (T * S * J - 1))


def test_visibility_bce_on_all_slots_with_clip():
    presence = torch.ones(B, T, S, dtype=torch.bool)
    presence[0, :, 1] = False  # empty right slot still supervised (target 0)
    logits = torch.zeros(B, T, S, dtype=DT)
    logits[0, 0, 1] = 100.0  # confident hallucination: BCE = 100, clipped to 5
    value = vis_loss(make_output(vis_logit=logits), make_targets(presence=presence), EXACT)
    expected = ((T * S - 1) * math.log(2.0) + 5.0) / (T * S)
    assert value.item() == pytest.approx(expected)


def test_acceleration_is_zero_on_constant_velocity_and_masked_on_gaps():
    frames = torch.arange(T, dtype=DT)
    track = torch.stack([0.01 * frames, -0.02 * frames, 0.4 + 0.005 * frames], -1)  # constant velocity
    transl = track[None, :, None].expand(B, T, S, 3).clone()
    assert acc_loss(make_output(transl=transl), make_targets(), EXACT).item() == pytest.approx(0.0, abs=1e-12)

    transl[0, 2, 0, 0] += 0.03  # one bump on the left hand at frame 2
    # second differences around it: frame1 +0.03, frame2 -0.06, frame3 +0.03 (L1 over xyz)
    # triples t = 1..3 per slot: 6 valid triples in all
    value = acc_loss(make_output(transl=transl), make_targets(), EXACT)
    assert value.item() == pytest.approx(0.12 / 6)

    presence = torch.ones(B, T, S, dtype=torch.bool)
    presence[0, 1, 0] = False  # left frame 1 missing: only the left triple at t=3 survives
    value = acc_loss(make_output(transl=transl), make_targets(presence=presence), EXACT)
    assert value.item() == pytest.approx(0.03 / 4)  # left t=3 (0.03) + right t=1..3 (0)


def test_shape_consistency_value_and_stop_gradient():
    betas = torch.zeros(B, T, S, 10, dtype=DT)
    betas[0, :, 0, 0] = torch.tensor([1.0, 2.0, 3.0, 4.0, 100.0])  # frame 4 invalid below
    betas.requires_grad_()
    presence = torch.ones(B, T, S, dtype=torch.bool)
    presence[0, 4, 0] = False
    value = shape_con_loss(make_output(betas=betas), make_targets(presence=presence), EXACT)
    # left mean over frames 0..3 = 2.5; squared deviations 2.25+0.25+0.25+2.25 = 5; 9 valid hands
    assert value.item() == pytest.approx(5.0 / 9)
    value.backward()
    # Gradient 2 (beta_t - sg(mean)) / N on valid frames, nothing on the invalid one.
    expected = torch.tensor([-1.5, -0.5, 0.5, 1.5, 0.0], dtype=DT) * 2 / 9
    assert torch.allclose(betas.grad[0, :, 0, 0], expected)


def test_shape_consistency_mean_is_detached(monkeypatch):
    """The temporal mean must enter the loss with requires_grad=False (sg)."""
    import vidihand.decoder.losses as losses

    seen = []
    real_detach = losses.torch.Tensor.detach

    def spy(self):
        out = real_detach(self)
        seen.append(out)
        return out

    monkeypatch.setattr(losses.torch.Tensor, "detach", spy)
    betas = torch.randn(B, T, S, 10, dtype=DT, requires_grad=True)
    shape_con_loss(make_output(betas=betas), make_targets(), EXACT)
    assert len(seen) == 1 and seen[0].shape == (B, 1, S, 10) and not seen[0].requires_grad


def test_disabled_term_leaves_total_but_is_reported():
    go = eye(B, T, S)
    go[0, 0, 0] = rot_z(0.5)
    transl = torch.zeros(B, T, S, 3, dtype=DT)
    transl[0, 0, 1, 0] = 0.1
    out = make_output(global_orient=go, transl=transl, joints3d=torch.zeros(B, T, S, J, 3, dtype=DT) + 0.5)
    full = decoder_loss(out, make_targets(), K, LossConfig(geodesic_eps=0.0))
    ablated = decoder_loss(out, make_targets(), K, LossConfig.from_dict({"disable": ["orient"], "geodesic_eps": 0.0}))
    assert full.terms["orient"].item() > 0
    assert ablated.terms["orient"].item() == pytest.approx(full.terms["orient"].item())
    assert ablated.total.item() == pytest.approx(full.total.item() - 0.2 * full.terms["orient"].item())
    weighted = sum(PAPER_WEIGHTS[k] * full.terms[k] for k in LOSS_TERMS)
    assert full.total.item() == pytest.approx(weighted.item())


def test_loss_config_rejects_unknown_terms():
    with pytest.raises(ValueError, match="unknown terms"):
        LossConfig(weights={"orientation": 1.0})
    with pytest.raises(ValueError, match="rotation_loss"):
        LossConfig(rotation_loss="l2")
    cfg = LossConfig.from_dict({"weights": {"trans": 1.5}})
    assert cfg.weights["trans"] == 1.5 and cfg.weights["joints3d"] == 2.0


def test_nan_placeholders_of_missing_labels_do_not_leak():
    presence = torch.ones(B, T, S, dtype=torch.bool)
    presence[0, :, 1] = False
    has_mano = presence.clone()
    has_mano[0, 0, 0] = False
    nan = float("nan")
    tg = make_targets(presence=presence, has_mano=has_mano)
    tg.joints3d[0, :, 1] = nan
    tg.joints2d[0, :, 1] = nan
    tg.transl[0, :, 1] = nan
    tg.global_orient[0, 0, 0] = nan
    tg.betas[0, 0, 0] = nan
    pred = make_output()
    pred.joints3d.requires_grad_()
    pred.global_orient.requires_grad_()
    pred.betas.requires_grad_()
    result = decoder_loss(pred, tg, K)
    result.total.backward()
    assert torch.isfinite(result.total)
    for t in (pred.joints3d, pred.global_orient, pred.betas):
        assert torch.isfinite(t.grad).all()


def test_targets_from_joints_masks_and_normalisation():
    joints = torch.zeros(B, T, S, J, 3, dtype=DT)
    joints[..., 2] = 0.5
    joints[0, 0, 0, 1] = torch.tensor([0.2, 0.0, 0.5])  # u = 40 + 40 = 80 >= unpadded width 70: off
    joints[0, 0, 0, 2] = torch.tensor([0.0, 0.0, -0.3])  # behind the camera: off
    presence = torch.ones(B, T, S, dtype=torch.bool)
    presence[0, 4, 1] = False
    tg = Targets.from_joints(joints, presence, K, torch.tensor([[70, 64]]), IMAGE_WH)
    assert tg.joints2d[0, 0, 0, 0].tolist() == pytest.approx([0.5, 0.5])
    assert tg.joints2d[0, 0, 0, 1].tolist() == pytest.approx([1.0, 0.5])
    assert not tg.joints_onscreen[0, 0, 0, 1] and not tg.joints_onscreen[0, 0, 0, 2]
    assert tg.joints_onscreen[0, 0, 0, 0] and not tg.joints_onscreen[0, 4, 1].any()
    assert tg.visible.sum() == T * S - 1
    assert not tg.has_mano.any()  # no MANO given: joint-only labels
    assert torch.equal(tg.transl, joints[..., 0, :])
