"""The dual-branch hand decoder: shapes, parameter budget, zero-initialised pieces, the in-plane
solve, the temporal mapping and the four component-ablation switches."""

import math

import pytest
import torch
from torch import nn

from vidihand.decoder import DecoderConfig, HandDecoder, paper_parameter_count
from vidihand.decoder.fusion import MutualFusion
from vidihand.decoder.heatmap_branch import DirectJointRegression, JointHeatmapBranch, soft_argmax
from vidihand.decoder.losses import LossConfig, Targets, decoder_loss, training_solve_mask
from vidihand.decoder.tokenizer import ray_angles, resize_spatial_table, sinusoidal_ray_encoding
from vidihand.decoder.upsampler import TemporalUpsampler, interpolate_to_frames, latent_to_frame_weights
from vidihand.hands.geometry import solve_inplane_translation
from vidihand.hands.mano import load_hand_models
from vidihand.hands.synthetic import write_synthetic_mano

B, C, F, H, W = 2, 16, 3, 4, 5
T = 9  # 4 (F - 1) + 1
K = torch.tensor([[60.0, 60.0, 40.0, 32.0], [50.0, 55.0, 38.0, 30.0]])


@pytest.fixture(scope="module")
def hand_models(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mano")
    write_synthetic_mano(folder, seed=0)
    return load_hand_models(folder)


def tiny(**overrides):
    return DecoderConfig.tiny(
        in_channels=C, width=32, ffn_dim=64, ray_hidden=32, offset_hidden=32, reg_hidden=32, vis_hidden=16, **overrides
    )


def make_decoder(hand_models, seed=0, **overrides):
    torch.manual_seed(seed)
    return HandDecoder(tiny(**overrides), hand_models)


def features(seed=1):
    return torch.randn(B, C, F, H, W, generator=torch.Generator().manual_seed(seed))


def perturb_zero_inits(model):
    """Give every zero-initialised layer random weights (as after some training)."""
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if not p.abs().sum():
                p.copy_(torch.randn(p.shape, generator=g) * 0.1)


def test_output_shapes_and_consistency(hand_models):
    out = make_decoder(hand_models)(features(), K, T)
    expected = {
        "vis_logit": (B, T, 2),
        "global_orient": (B, T, 2, 3, 3),
        "hand_pose": (B, T, 2, 15, 3, 3),
        "betas": (B, T, 2, 10),
        "log_depth": (B, T, 2),
        "transl": (B, T, 2, 3),
        "joints_rel": (B, T, 2, 21, 3),
        "joints3d": (B, T, 2, 21, 3),
        "vertices": (B, T, 2, 778, 3),
        "joints2d": (B, T, 2, 21, 2),
        "joints2d_init": (B, T, 2, 21, 2),
        "solve_mask": (B, T, 2, 21),
        "vis_logit_latent": (B, F, 2),
        "joints2d_latent": (B, F, 2, 21, 2),
        "heatmap_logits": (B, F, 2, 21, H, W),
    }
    for name, shape in expected.items():
        assert tuple(getattr(out, name).shape) == shape, name
    assert out.grid_hw == (H, W) and out.image_wh == (16 * W, 16 * H)
    R = out.global_orient
    assert torch.allclose(R.transpose(-1, -2) @ R, torch.eye(3).expand_as(R), atol=1e-5)
    assert torch.allclose(torch.linalg.det(out.hand_pose), torch.ones(B, T, 2, 15), atol=1e-5)
    assert torch.allclose(out.joints3d, out.joints_rel + out.transl[..., None, :])
    assert torch.allclose(out.joints_rel[..., 0, :], torch.zeros(B, T, 2, 3), atol=1e-6)
    assert torch.allclose(out.transl[..., 2], out.log_depth.exp())
    # Slots use their own side's model: identical inputs would otherwise give identical joints.
    left = hand_models["left"](
        out.global_orient[:, :, 0].reshape(-1, 3, 3),
        out.hand_pose[:, :, 0].reshape(-1, 15, 3, 3),
        out.betas[:, :, 0].reshape(-1, 10),
    )
    assert torch.allclose(out.joints_rel[:, :, 0].reshape(-1, 21, 3), left.joints, atol=1e-6)


def paper_formula_parameters(cfg: DecoderConfig) -> int:
    """The paper's decoder counted from its description, independently of the module code."""
    h, c = cfg.width, cfg.in_channels
    linear = lambda i, o: i * o + o  # noqa: E731
    ln = 2 * h
    mha = 3 * h * h + 3 * h + linear(h, h)
    layer = 2 * mha + linear(h, cfg.ffn_dim) + linear(cfg.ffn_dim, h) + 3 * ln
    mlp = lambda hid, out: linear(h, hid) + linear(hid, out)  # noqa: E731
    tokenizer = linear(c, h) + ln + h * 30 * 42 + 21 * h + linear(32, 512) + linear(512, h)
    hand_branch = 2 * h + 4 * layer
    heatmap = linear(h, 2 * 21)
    fusion = 2 * mha + 2 * ln
    offset = mlp(256, 2)
    visibility = layer + mlp(128, 1)
    regression = 2 * layer + mlp(256, 6) + mlp(256, 90) + mlp(256, 10) + mlp(256, 1)
    upsampler = 2 * (h * h * 5 + h) + (h * 7 + h) + linear(h, h)
    return tokenizer + hand_branch + heatmap + fusion + offset + visibility + regression + upsampler


def test_paper_preset_has_the_papers_37m_parameters():
    count = paper_parameter_count()  # built on the meta device: no memory, no forward
    assert count == paper_formula_parameters(DecoderConfig.paper())
    # The paper says "a 37-million-parameter network": a figure rounded to the million, so the
    # count must lie in [36.5 M, 37.5 M). Ours is 36.92 M.
    assert 36.5e6 <= count < 37.5e6
    assert count == 36_917_144  # the same for every input grid: the spatial table is interpolated


def test_head_inplane_solve_is_the_geometry_function(hand_models):
    model = make_decoder(hand_models)
    perturb_zero_inits(model)  # non-trivial anchors
    g = torch.Generator().manual_seed(3)
    mask = torch.rand(B, T, 2, 21, generator=g) > 0.3
    out = model(features(), K, T, solve_mask=mask)
    anchors_px = out.joints2d * torch.tensor(out.image_wh, dtype=torch.float32)
    k = K[:, None, None].expand(B, T, 2, 4)
    t_xy = solve_inplane_translation(out.joints_rel, anchors_px, out.log_depth.exp(), k, mask)
    assert torch.allclose(out.transl[..., :2], t_xy, atol=1e-6)
    assert torch.equal(out.solve_mask, mask)
    # The solved shift makes the masked joints' reprojection residual orthogonal to d u / d t^x:
    # i.e. it is the least-squares optimum (perturbing t^x can only increase the masked error).
    z = out.joints3d[..., 2]
    u = K[:, None, None, None, 0] * out.joints3d[..., 0] / z + K[:, None, None, None, 2]
    grad = ((u - anchors_px[..., 0]) * K[:, None, None, None, 0] / z * mask).sum(-1)
    assert grad.abs().max() < 1e-2  # pixels * (px/m): float32 round-off only


def test_inference_gate_uses_predictions_only(hand_models):
    model = make_decoder(hand_models)
    perturb_zero_inits(model)
    with torch.no_grad():
        model.anchor_offset.mlp[-1].bias.copy_(torch.tensor([0.35, 0.0]))  # push anchors right
    out = model(features(), K, T)
    anchors_px = out.joints2d * torch.tensor(out.image_wh, dtype=torch.float32)
    inside = (anchors_px >= 0).all(-1) & (anchors_px[..., 0] < 16 * W) & (anchors_px[..., 1] < 16 * H)
    in_front = out.joints_rel[..., 2] + out.log_depth.exp()[..., None] > 0.05
    assert torch.equal(out.solve_mask, inside & in_front)
    assert 0 < out.solve_mask.sum() < out.solve_mask.numel()
    narrow = model(features(), K, T, image_size=torch.tensor([[40, 64], [40, 64]]))
    assert torch.equal(narrow.solve_mask, out.solve_mask & (anchors_px[..., 0] < 40))
    assert narrow.solve_mask.sum() < out.solve_mask.sum()


def test_zero_initialised_pieces_are_zero_at_init(hand_models):
    model = make_decoder(hand_models)
    zero = {
        "ray MLP output": model.tokenizer.ray_pe.mlp[-1],
        "fusion hand out-proj": model.fusion.hand_from_joints.out_proj,
        "fusion joint out-proj": model.fusion.joints_from_hand.out_proj,
        "offset MLP last layer": model.anchor_offset.mlp[-1],
        "upsampler residual": model.head.upsampler.refine[-1],
    }
    for name, layer in zero.items():
        assert layer.weight.abs().sum() == 0 and layer.bias.abs().sum() == 0, name
    # Behaviour that follows: K does not change the tokens, anchors pass through unchanged,
    # fusion is LN of its inputs, the upsampler's residual vanishes.
    x = features()
    assert torch.equal(model.tokenizer(x, K), model.tokenizer(x, K * 1.7))
    out = model(x, K, T)
    assert torch.equal(out.joints2d, out.joints2d_init)
    qh, qj = torch.randn(B, F, 2, 32), torch.randn(B, F, 2, 21, 32)
    fh, fj = model.fusion(qh, qj)
    assert torch.allclose(fh, model.fusion.norm_hand(qh)) and torch.allclose(fj, model.fusion.norm_joint(qj))
    assert model.head.upsampler.refine(torch.randn(3, 32, T)).abs().max() == 0


def test_slot_queries_start_different(hand_models):
    q = make_decoder(hand_models).hand_branch.queries
    assert (q[0] - q[1]).norm() > 0.5 * (q[0].norm() + q[1].norm())


def test_latent_to_frame_mapping():
    w = latent_to_frame_weights(3, 9)
    assert torch.allclose(w.sum(-1), torch.ones(9))
    # latent 0 = frame 0; latent 1 centred on frames 1..4 (2.5); latent 2 on 5..8 (6.5)
    assert w[0].tolist() == [1, 0, 0]
    assert w[1].tolist() == pytest.approx([0.6, 0.4, 0.0])
    assert w[3].tolist() == pytest.approx([0.0, 0.875, 0.125])
    assert w[7].tolist() == [0, 0, 1] and w[8].tolist() == [0, 0, 1]
    ramp = interpolate_to_frames(torch.tensor([[0.0, 2.5, 6.5]]), 9)
    assert ramp[0, :7].tolist() == pytest.approx([0, 1, 2, 3, 4, 5, 6])  # exact between centres
    with pytest.raises(ValueError, match="decode to 9 video frames"):
        latent_to_frame_weights(3, 10)


def test_upsampler_is_interpolation_then_mixer_at_init():
    up = TemporalUpsampler(8, frames_per_latent=4)
    x = torch.randn(2, 3, 2, 8)
    lin = interpolate_to_frames(x, 9, dim=1)  # [2, 9, 2, 8]
    expected = up.mixer(lin.permute(0, 2, 3, 1).reshape(4, 8, 9)).reshape(2, 2, 8, 9).permute(0, 3, 1, 2)
    assert torch.allclose(up(x, 9), expected, atol=1e-6)


def test_ray_angles_and_encoding():
    k = torch.tensor([[100.0, 50.0, 24.0, 8.0]])
    alpha, eta = ray_angles(k, (2, 3), patch_px=16)
    # token (i=1, j=2): u = 2.5 * 16 = 40, v = 1.5 * 16 = 24
    assert alpha[0, 1, 2].item() == pytest.approx(math.atan((40 - 24) / 100))
    assert eta[0, 1, 2].item() == pytest.approx(math.atan((24 - 8) / 50))
    assert alpha[0, 0, 1].item() == pytest.approx(math.atan((24 - 24) / 100))
    code = sinusoidal_ray_encoding(torch.tensor([0.3]), torch.tensor([-0.2]), 8)
    assert code.shape == (1, 32)
    assert code[0, 4:8].tolist() == pytest.approx(
        [math.sin(0.6), math.cos(0.6), math.sin(-0.4), math.cos(-0.4)], abs=1e-6
    )  # band 2^1


def test_soft_argmax_of_a_peak_is_the_token_centre():
    logits = torch.full((1, 4 * 5), -50.0)
    logits[0, 2 * 5 + 3] = 50.0  # token (i=2, j=3)
    attention, anchor = soft_argmax(logits, (4, 5))
    assert anchor[0].tolist() == pytest.approx([3.5 / 5, 2.5 / 4])
    assert attention.sum().item() == pytest.approx(1.0)


def test_visibility_branch_is_gradient_detached(hand_models):
    model = make_decoder(hand_models)
    out = model(features(), K, T)
    out.vis_logit.sum().backward()
    shared = list(model.tokenizer.parameters()) + list(model.hand_branch.parameters())
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in shared)
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.head.vis_mlp.parameters())


def test_hand_models_are_not_in_the_checkpoint(hand_models):
    model = make_decoder(hand_models)
    assert not any("v_template" in k or "shapedirs" in k for k in model.state_dict())
    bare = HandDecoder(tiny())
    bare.load_state_dict(model.state_dict())
    with pytest.raises(RuntimeError, match="no hand models"):
        bare(features(), K, T)


def test_every_grid_decodes_through_the_reference_tables(hand_models):
    """The spatial table is interpolated: a decoder whose table was sized at a 30x42-like grid
    (tiny: 6 x 8) runs on wider (6 x 11, a 16:9 30x54-like grid) and portrait (11 x 6) grids with
    the same weights; the temporal table still bounds the latent frame count."""
    model = make_decoder(hand_models, max_grid_hw=(6, 8))
    perturb_zero_inits(model)  # as after training: the ray code and heads are non-zero
    count = model.num_parameters()
    state = {k: v.clone() for k, v in model.state_dict().items()}
    fresh = make_decoder(hand_models, seed=3, max_grid_hw=(6, 8))
    fresh.load_state_dict(state)  # a checkpoint of the reference grid loads unchanged
    model.eval(), fresh.eval()
    for h, w in [(6, 11), (11, 6), (6, 8), (3, 4)]:
        feats = torch.randn(1, C, 2, h, w, generator=torch.Generator().manual_seed(h * 100 + w))
        k = torch.tensor([[8.0 * w, 8.0 * w, 8.0 * w, 8.0 * h]])
        with torch.no_grad():
            out, again = model(feats, k), fresh(feats, k)
        assert out.grid_hw == (h, w) and out.image_wh == (16 * w, 16 * h)
        assert out.transl.shape == (1, 5, 2, 3) and torch.isfinite(out.transl).all()
        assert torch.equal(out.transl, again.transl)
    assert model.num_parameters() == count  # no table grows with the grid
    # Identity at the reference grid, bilinear interpolation elsewhere
    table = model.tokenizer.spatial_pe
    assert torch.equal(resize_spatial_table(table, (6, 8)), table.flatten(1).T)
    wide = resize_spatial_table(table, (6, 11)).T.reshape(-1, 6, 11)
    expected = torch.nn.functional.interpolate(table[None], size=(6, 11), mode="bilinear", align_corners=False)[0]
    assert torch.allclose(wide, expected)
    with pytest.raises(ValueError, match="more than the decoder's temporal table"):
        model(torch.randn(1, C, 22, 6, 11), K[:1])


def test_ablation_ray_pe_off(hand_models):
    full, ablated = make_decoder(hand_models), make_decoder(hand_models, ray_pe=False)
    assert ablated.tokenizer.ray_pe is None
    assert full.num_parameters() - ablated.num_parameters() == sum(
        p.numel() for p in full.tokenizer.ray_pe.parameters()
    )
    perturb_zero_inits(full)
    perturb_zero_inits(ablated)
    x = features()
    assert not torch.allclose(full.tokenizer(x, K), full.tokenizer(x, K * 1.5))
    assert torch.equal(ablated.tokenizer(x, K), ablated.tokenizer(x, K * 1.5))


def test_ablation_heatmap_branch_to_direct_regression(hand_models):
    ablated = make_decoder(hand_models, heatmap_branch=False)
    assert isinstance(ablated.joint_branch, DirectJointRegression)
    assert not any(isinstance(m, nn.Conv2d) for m in ablated.modules())
    assert isinstance(make_decoder(hand_models).joint_branch, JointHeatmapBranch)
    perturb_zero_inits(ablated)
    out = ablated(features(), K, T)
    assert out.heatmap_logits is None
    assert torch.equal(out.joints2d_init, torch.full_like(out.joints2d_init, 0.5))
    assert not torch.allclose(out.joints2d, out.joints2d_init)  # coordinates come from regression


def test_ablation_fusion_off(hand_models):
    full, ablated = make_decoder(hand_models), make_decoder(hand_models, fusion=False)
    assert ablated.fusion is None and isinstance(full.fusion, MutualFusion)
    assert not any(isinstance(m, MutualFusion) for m in ablated.modules())
    assert full.num_parameters() - ablated.num_parameters() == sum(p.numel() for p in full.fusion.parameters())


def test_ablation_free_translation_regression(hand_models):
    full, ablated = make_decoder(hand_models), make_decoder(hand_models, mixed_projection=False)
    assert full.head.transl_xy_mlp is None and ablated.head.transl_xy_mlp is not None
    for model in (full, ablated):
        perturb_zero_inits(model)
    x = features()
    before_full, before_abl = full(x, K, T).transl, ablated(x, K, T).transl
    with torch.no_grad():  # move the anchors: only the solved translation may follow them
        full.anchor_offset.mlp[-1].bias.add_(0.05)
        ablated.anchor_offset.mlp[-1].bias.add_(0.05)
    assert not torch.allclose(full(x, K, T).transl[..., :2], before_full[..., :2])
    assert torch.equal(ablated(x, K, T).transl, before_abl)


def test_config_presets_and_dict():
    assert DecoderConfig.from_dict({"preset": "tiny", "in_channels": 48}).in_channels == 48
    assert DecoderConfig.from_dict({"preset": "paper", "fusion": False}).fusion is False
    cfg = DecoderConfig.paper()
    assert DecoderConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown keys"):
        DecoderConfig.from_dict({"widht": 3})
    with pytest.raises(ValueError, match="divisible"):
        DecoderConfig(width=100, num_heads=8)


def test_one_optimisation_step_reduces_the_loss(hand_models):
    model = make_decoder(hand_models)
    g = torch.Generator().manual_seed(5)
    x = features()
    joints = torch.randn(B, T, 2, 21, 3, generator=g) * 0.03 + torch.tensor([0.0, 0.0, 0.4])
    presence = torch.ones(B, T, 2, dtype=torch.bool)
    presence[0, :, 1] = False  # one empty slot: only the visibility term sees it
    targets = Targets.from_joints(joints, presence, K, torch.tensor([[80, 64], [80, 64]]), (16 * W, 16 * H))
    mask = training_solve_mask(targets, (H, W))
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)

    def loss():
        return decoder_loss(model(x, K, T, solve_mask=mask), targets, K, LossConfig()).total

    before = loss()
    optimiser.zero_grad()
    before.backward()
    optimiser.step()
    with torch.no_grad():
        after = loss()
    assert torch.isfinite(before) and after < before


def test_float16_cached_features_decode_in_float32(hand_models):
    model = make_decoder(hand_models)
    x = features()
    out16 = model(x.half(), K, T)
    out32 = model(x.half().float(), K, T)
    assert out16.transl.dtype == torch.float32
    assert torch.allclose(out16.joints3d, out32.joints3d)


def test_solve_with_no_gated_joint_falls_back_to_joints_in_front():
    from vidihand.decoder.head import solve_translation

    g = torch.Generator().manual_seed(11)
    joints = torch.randn(2, 21, 3, generator=g) * 0.05
    joints[0, :5, 2] = -1.0  # five joints of hand 0 behind the camera at t^z = 0.5
    anchors = torch.rand(2, 21, 2, generator=g) * 60
    tz = torch.tensor([0.5, 0.6])
    k = K[:1].expand(2, 4)
    empty = torch.zeros(2, 21, dtype=torch.bool)
    in_front = joints[..., 2] + tz[:, None] > 0.05
    assert in_front[0].sum() == 16
    expected = solve_inplane_translation(joints, anchors, tz, k, in_front)
    got = solve_translation(joints, anchors, tz, k, empty)
    assert torch.allclose(got[..., :2], expected) and torch.equal(got[..., 2], tz)
    partial = empty.clone()
    partial[:, 3:9] = True  # a non-empty gate is used as given
    assert torch.allclose(
        solve_translation(joints, anchors, tz, k, partial)[..., :2],
        solve_inplane_translation(joints, anchors, tz, k, partial),
    )


def test_anchor_offset_applies_at_video_frame_rate_as_the_paper(hand_models):
    """tex:172-177: P_final_t = P_init_t + h_off(Q~joint_t) after upsampling; the ablation refines per
    latent frame and interpolates. h_off is nonlinear, so the two differ once it is trained."""
    from vidihand.decoder.upsampler import interpolate_to_frames

    x = features()
    outs = {}
    for rate in ("frame", "latent"):
        model = make_decoder(hand_models, anchor_offset_rate=rate)
        perturb_zero_inits(model)
        seen = []
        model.anchor_offset.register_forward_hook(lambda m, inp, out: seen.append((inp[0].detach(), out.detach())))
        with torch.no_grad():
            outs[rate] = out = model(x, K, T)
        offsets = out.joints2d - out.joints2d_init
        if rate == "frame":
            q_frames, h = seen[-1]
            assert q_frames.shape[:2] == (B, T)  # h_off saw one descriptor per video frame
            q_latent = seen[0][0]
            assert q_latent.shape[:2] == (B, F)
            torch.testing.assert_close(q_frames, interpolate_to_frames(q_latent, T, 4, dim=1))
            torch.testing.assert_close(offsets, h.float())
        else:
            ((q_latent, h),) = seen
            assert q_latent.shape[:2] == (B, F)
            torch.testing.assert_close(offsets, interpolate_to_frames(h.float(), T, 4, dim=1))
    # Same weights, same latent-frame anchors (frame 0 and every 4th frame sit on a latent centre
    # only at frame 0): in between, the paper's path differs from interpolating refined anchors.
    torch.testing.assert_close(outs["frame"].joints2d[:, 0], outs["latent"].joints2d[:, 0])
    assert (outs["frame"].joints2d[:, 1:] - outs["latent"].joints2d[:, 1:]).abs().max() > 1e-4
    with pytest.raises(ValueError, match="anchor_offset_rate"):
        tiny(anchor_offset_rate="video")
