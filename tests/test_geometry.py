import numpy as np
import pytest
import torch

from vidihand.hands.geometry import (
    axis_angle_to_matrix,
    geodesic_distance,
    matrix_to_axis_angle,
    matrix_to_rot6d,
    procrustes_align,
    project_points,
    rot6d_to_matrix,
    solve_inplane_translation,
)


def random_rotations(n, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    q = torch.nn.functional.normalize(torch.randn(n, 4, generator=g, dtype=dtype), dim=-1)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def test_rot6d_round_trip_and_column_convention():
    R = random_rotations(64)
    x = matrix_to_rot6d(R)
    assert torch.allclose(x[:, 0:3], R[:, :, 0]) and torch.allclose(x[:, 3:6], R[:, :, 1])
    assert torch.allclose(rot6d_to_matrix(x), R, atol=1e-12)


def test_rot6d_gram_schmidt_of_unnormalised_input():
    x = torch.tensor([[2.0, 0.0, 0.0, 1.0, 3.0, 0.0]], dtype=torch.float64)
    R = rot6d_to_matrix(x)[0]
    expected = torch.tensor([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.float64)
    assert torch.allclose(R, expected)
    R = rot6d_to_matrix(torch.randn(32, 6, dtype=torch.float64))
    assert torch.allclose(R.transpose(-1, -2) @ R, torch.eye(3, dtype=torch.float64).expand(32, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(32, dtype=torch.float64))


def test_axis_angle_known_value():
    R = axis_angle_to_matrix(torch.tensor([0.0, 0.0, np.pi / 2], dtype=torch.float64))
    expected = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64)
    assert torch.allclose(R, expected, atol=1e-15)


@pytest.mark.parametrize("angle", [0.0, 1e-10, 1e-5, 0.7, 2.5, np.pi - 1e-7, np.pi])
def test_axis_angle_round_trip_including_near_zero_and_pi(angle):
    g = torch.Generator().manual_seed(1)
    axis = torch.nn.functional.normalize(torch.randn(50, 3, generator=g, dtype=torch.float64), dim=-1)
    aa = axis * angle
    R = axis_angle_to_matrix(aa)
    back = matrix_to_axis_angle(R)
    assert torch.isfinite(back).all()
    assert torch.allclose(axis_angle_to_matrix(back), R, atol=1e-10)
    assert torch.allclose(back.norm(dim=-1), torch.full((50,), angle, dtype=torch.float64), atol=1e-7)
    if angle < 3.0:  # at π the axis sign is ambiguous; elsewhere the vector itself must come back
        assert torch.allclose(back, aa, atol=1e-9)


def test_axis_angle_gradient_finite_at_zero():
    aa = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    axis_angle_to_matrix(aa).sum().backward()
    assert torch.isfinite(aa.grad).all()


def test_geodesic_distance_np_and_torch():
    R1 = random_rotations(20, seed=2)
    delta = axis_angle_to_matrix(torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64))
    R2 = R1 @ delta
    expected = np.full(20, np.linalg.norm([0.3, -0.2, 0.5]))
    assert np.allclose(geodesic_distance(R1, R2).numpy(), expected, atol=1e-7)
    out = geodesic_distance(R1.numpy(), R2.numpy())
    assert isinstance(out, np.ndarray) and np.allclose(out, expected, atol=1e-7)
    assert geodesic_distance(np.eye(3), np.eye(3)) == 0.0  # clamp keeps rounding out of arccos


def test_project_points_matches_formula_and_floors_depth():
    pts = np.array([[[0.1, -0.2, 0.5], [0.0, 0.0, -1.0]]])  # [1, 2, 3]
    K = np.array([[500.0, 400.0, 320.0, 240.0]])
    uv = project_points(pts, K)
    assert isinstance(uv, np.ndarray)
    assert np.allclose(uv[0, 0], [500 * 0.1 / 0.5 + 320, 400 * -0.2 / 0.5 + 240])
    assert np.allclose(uv[0, 1], [320, 240])  # x = 0 stays on the axis even behind the camera
    pts_t = torch.tensor([[1.0, 1.0, 0.001]])
    assert torch.allclose(
        project_points(pts_t, torch.tensor([100.0, 100.0, 0.0, 0.0])), torch.tensor([[10000.0, 10000.0]])
    )


def test_project_points_depth_rule_never_gives_inf_or_a_mirrored_pixel():
    K = (100.0, 80.0, 50.0, 40.0)  # a plain (fx, fy, cx, cy) tuple serves too
    x, y = 0.2, -0.1  # right of and above the principal point
    pts = np.array([[x, y, 0.5], [x, y, 0.01], [x, y, 0.005], [x, y, 0.0], [x, y, -0.5]])
    in_front = np.array([[100 * x / 0.5 + 50, 80 * y / 0.5 + 40], [100 * x / 0.01 + 50, 80 * y / 0.01 + 40]])
    floor = project_points(pts, K)
    np.testing.assert_allclose(floor[:2], in_front, rtol=1e-12)
    # nearer than 1 cm, at the camera or behind it: as if at 1 cm, so finite and on its own side
    np.testing.assert_array_equal(floor[2:], np.broadcast_to(floor[1], (3, 2)))
    assert np.all(floor[:, 0] > 50) and np.all(floor[:, 1] < 40)
    nan = project_points(pts, K, near="nan")
    np.testing.assert_array_equal(nan[:2], floor[:2])  # the rule changes nothing in front
    assert np.isnan(nan[2:]).all()
    t = project_points(torch.from_numpy(pts), torch.tensor(K, dtype=torch.float64), 0.01, "nan")
    assert torch.equal(t[:2], torch.from_numpy(floor[:2])) and t[2:].isnan().all()
    with pytest.raises(ValueError, match="near must be"):
        project_points(pts, K, near="clamp")


def test_tensor_first_argument_keeps_tensor_output_and_gradient():
    pts = torch.tensor([[0.1, 0.2, 0.5]], dtype=torch.float64, requires_grad=True)
    uv = project_points(pts, np.array([100.0, 100.0, 10.0, 20.0]))
    assert isinstance(uv, torch.Tensor) and uv.requires_grad
    uv.sum().backward()
    assert torch.allclose(
        pts.grad, torch.tensor([[200.0, 200.0, -(100 * 0.1 + 100 * 0.2) / 0.25]], dtype=torch.float64)
    )


def test_procrustes_recovers_known_similarity():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(4, 21, 3))
    R = random_rotations(4, seed=3).numpy()
    s = np.array([0.5, 1.0, 2.0, 3.3])
    t = rng.normal(size=(4, 1, 3))
    T = s[:, None, None] * P @ R.transpose(0, 2, 1) + t
    aligned = procrustes_align(P, T)
    assert np.allclose(aligned, T, atol=1e-10)
    # Against a hand-unrolled version of docs/evaluation.md §4 on noisy data (a reflection case too).
    T_noisy = T + rng.normal(scale=0.05, size=T.shape)
    T_noisy[3] = T_noisy[3] * np.array([-1.0, 1.0, 1.0])
    for b in range(4):
        pc = P[b] - P[b].mean(0)
        tc = T_noisy[b] - T_noisy[b].mean(0)
        U, S, Vt = np.linalg.svd(pc.T @ tc)
        V = Vt.T
        Rb = V @ np.diag([1, 1, np.linalg.det(V @ U.T)]) @ U.T
        sb = np.trace(Rb @ (pc.T @ tc)) / np.trace(pc.T @ pc)
        ref = sb * pc @ Rb.T + T_noisy[b].mean(0)
        assert np.allclose(procrustes_align(P[b], T_noisy[b]), ref, atol=1e-10)
        assert np.isclose(np.linalg.det(Rb), 1.0)


def test_procrustes_torch_float32_and_mixed_precision():
    P = torch.randn(2, 21, 3)
    out = procrustes_align(P, 2 * P + 1)
    assert out.dtype == torch.float32 and torch.allclose(out, 2 * P + 1, atol=1e-4)
    mixed = procrustes_align(P.numpy(), (2 * P + 1).double().numpy())
    assert mixed.dtype == np.float64 and np.allclose(mixed, 2 * P.double().numpy() + 1, atol=1e-5)


def _lstsq_reference(X, uv, tz, K, mask):
    fx, fy, cx, cy = K
    z = X[:, 2] + tz
    out = np.zeros(2)
    for axis, (f, c) in enumerate([(fx, cx), (fy, cy)]):
        rows = mask.astype(bool)
        if not rows.any():
            continue
        A = (f / z[rows])[:, None]
        b = uv[rows, axis] - c - f * X[rows, axis] / z[rows]
        out[axis] = np.linalg.lstsq(A, b, rcond=None)[0][0]
    return out


def test_inplane_solve_matches_lstsq_under_random_masks():
    rng = np.random.default_rng(4)
    B, J = 32, 21
    X = rng.normal(scale=0.04, size=(B, J, 3))
    tz = rng.uniform(0.3, 0.8, size=B)
    K = np.stack(
        [rng.uniform(300, 600, B), rng.uniform(300, 600, B), rng.uniform(100, 300, B), rng.uniform(100, 300, B)], -1
    )
    uv = rng.uniform(0, 500, size=(B, J, 2))
    mask = rng.random((B, J)) < rng.uniform(0.05, 1.0, size=(B, 1))
    mask[0] = False  # fully masked sample
    mask[1] = False
    mask[1, 7] = True  # a single joint
    uv[~mask] = np.nan  # garbage where masked must not leak in
    out = solve_inplane_translation(X, uv, tz, K, mask)
    for b in range(B):
        assert np.allclose(out[b], _lstsq_reference(X[b], np.nan_to_num(uv[b]), tz[b], K[b], mask[b]), atol=1e-9)
    assert np.all(out[0] == 0.0)


def test_inplane_solve_recovers_true_translation():
    X = torch.randn(5, 21, 3, dtype=torch.float64) * 0.04
    X[:, 0] = 0
    t = torch.tensor([[0.05, -0.1, 0.5]], dtype=torch.float64).expand(5, 3)
    K = torch.tensor([500.0, 480.0, 320.0, 240.0], dtype=torch.float64).expand(5, 4)
    uv = project_points(X + t[:, None], K)
    got = solve_inplane_translation(X, uv, t[:, 2], K, torch.ones(5, 21, dtype=torch.bool))
    assert torch.allclose(got, t[:, :2], atol=1e-12)


def test_inplane_solve_gradcheck_and_masked_sample_gradients():
    g = torch.Generator().manual_seed(5)
    B, J = 3, 6
    X = (torch.randn(B, J, 3, generator=g, dtype=torch.float64) * 0.04).requires_grad_()
    uv = (torch.rand(B, J, 2, generator=g, dtype=torch.float64) * 300).requires_grad_()
    tz = (torch.rand(B, generator=g, dtype=torch.float64) * 0.5 + 0.3).requires_grad_()
    K = torch.tensor([[400.0, 410.0, 150.0, 120.0]], dtype=torch.float64).expand(B, 4).clone().requires_grad_()
    mask = torch.tensor([[1, 1, 0, 1, 0, 1], [0, 0, 0, 0, 0, 0], [0, 0, 1, 0, 0, 0]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda *a: solve_inplane_translation(*a, mask), (X, uv, tz, K))
    # Fully masked sample: zeros, and a joint behind the camera there must not produce NaN gradients.
    X2 = X.detach().clone()
    X2[1, :, 2] = -tz.detach()[1]  # z_j = 0 exactly for every joint of sample 1
    X2.requires_grad_()
    out = solve_inplane_translation(X2, uv, tz, K, mask)
    assert torch.all(out[1] == 0)
    out.sum().backward()
    for t in (X2, uv, tz, K):
        assert torch.isfinite(t.grad).all()
    assert torch.all(X2.grad[1] == 0) and torch.all(uv.grad[1] == 0)
