import logging
import pickle
import sys
import types

import numpy as np
import pytest
import torch

from vidihand.conventions import MANO_TO_OPENPOSE, TIP_VERTEX_IDS
from vidihand.hands.mano import (
    HandModel,
    HandModelError,
    fix_left_shapedirs,
    load_hand_models,
    load_mano_pickle,
)
from vidihand.hands.synthetic import mirror_model, write_synthetic_mano


@pytest.fixture(scope="module")
def mano_dir(tmp_path_factory):
    return write_synthetic_mano(tmp_path_factory.mktemp("mano"), seed=0)


def rodrigues(aa):
    theta = np.linalg.norm(aa)
    if theta < 1e-12:
        return np.eye(3)
    k = aa / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def numpy_lbs(data, R_global, R_pose, betas):
    """Textbook MANO LBS, written independently, one sample at a time, with explicit loops."""
    parents = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]
    v = data["v_template"] + np.tensordot(data["shapedirs"], betas, axes=([2], [0]))
    J = data["J_regressor"] @ v
    rots = [R_global] + list(R_pose)
    feat = np.concatenate([(R - np.eye(3)).ravel() for R in rots[1:]])
    v = v + np.tensordot(data["posedirs"], feat, axes=([2], [0]))
    G = []
    for j in range(16):
        local = np.eye(4)
        local[:3, :3] = rots[j]
        local[:3, 3] = J[j] - (J[parents[j]] if j else 0)
        G.append(local if j == 0 else G[parents[j]] @ local)
    posed_J = np.array([g[:3, 3] for g in G])
    verts = np.zeros_like(v)
    for i in range(len(v)):
        T = np.zeros((4, 4))
        for j in range(16):
            Gj = G[j].copy()
            Gj[:3, 3] -= Gj[:3, :3] @ J[j]
            T += data["weights"][i, j] * Gj
        verts[i] = T[:3, :3] @ v[i] + T[:3, 3]
    joints = np.concatenate([posed_J, verts[list(TIP_VERTEX_IDS)]])[list(MANO_TO_OPENPOSE)]
    return verts - joints[0], joints - joints[0]


def random_params(seed, B=2):
    rng = np.random.default_rng(seed)
    go = np.stack([rodrigues(rng.normal(size=3)) for _ in range(B)])
    hp = np.stack([[rodrigues(rng.normal(scale=0.5, size=3)) for _ in range(15)] for _ in range(B)])
    betas = rng.normal(size=(B, 10))
    return go, hp, betas


@pytest.mark.parametrize("side", ["right", "left"])
def test_layer_matches_independent_numpy_lbs(mano_dir, side):
    model = HandModel.from_mano(mano_dir, side)
    data = load_mano_pickle(mano_dir / f"MANO_{side.upper()}.pkl")
    go, hp, betas = random_params(1)
    out = model(torch.from_numpy(go), torch.from_numpy(hp), torch.from_numpy(betas))
    assert out.vertices.shape == (2, 778, 3) and out.joints.shape == (2, 21, 3)
    assert out.vertices.dtype == torch.float64
    for b in range(2):
        verts, joints = numpy_lbs(data, go[b], hp[b], betas[b])
        assert np.abs(out.vertices[b].numpy() - verts).max() < 1e-5
        assert np.abs(out.joints[b].numpy() - joints).max() < 1e-5
    # float32 in, float32 out, same numbers
    out32 = model(*(torch.from_numpy(a).float() for a in (go, hp, betas)))
    assert out32.joints.dtype == torch.float32
    assert torch.allclose(out32.joints.double(), out.joints, atol=1e-5)


def test_tips_are_the_fingertip_vertices_and_wrist_is_origin(mano_dir):
    model = HandModel.from_mano(mano_dir, "right")
    go, hp, betas = (torch.from_numpy(a) for a in random_params(2))
    out = model(go, hp, betas)
    assert torch.equal(out.joints[:, [4, 8, 12, 16, 20]], out.vertices[:, [745, 317, 444, 556, 673]])
    assert torch.all(out.joints[:, 0] == 0)
    # The synthetic template puts those ids at the ends of the digits: the farthest vertices
    # from the wrist along each digit, and farther than the digit's DIP joint.
    canon = model.canonical_joints()
    for tip, dip in zip([4, 8, 12, 16, 20], [3, 7, 11, 15, 19]):
        assert np.linalg.norm(canon[tip]) > np.linalg.norm(canon[dip]) + 0.015


def test_canonical_joints_is_the_flat_identity_hand(mano_dir):
    model = HandModel.from_mano(mano_dir, "left")
    data = load_mano_pickle(mano_dir / "MANO_LEFT.pkl")
    expected = np.concatenate([data["J_regressor"] @ data["v_template"], data["v_template"][list(TIP_VERTEX_IDS)]])
    expected = expected[list(MANO_TO_OPENPOSE)]
    canon = model.canonical_joints()
    assert canon.dtype == np.float64 and canon.shape == (21, 3)
    assert np.allclose(canon, expected - expected[0])
    eye = torch.eye(3, dtype=torch.float64)
    out = model(eye[None], eye.expand(1, 15, 3, 3), torch.zeros(1, 10, dtype=torch.float64))
    assert np.allclose(out.joints[0].numpy(), canon, atol=1e-12)


def test_left_is_mirror_of_right(mano_dir):
    models = load_hand_models(mano_dir)
    assert models["left"].side == "left" and models["right"].side == "right"
    assert models["right"].faces.dtype == np.int64 and models["right"].faces.shape == (1538, 3)
    go, hp, betas = (torch.from_numpy(a) for a in random_params(3))
    M = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    right = models["right"](go, hp, betas)
    left = models["left"](M @ go @ M, M @ hp @ M, betas)
    assert torch.allclose(left.vertices, right.vertices @ M, atol=1e-10)
    assert torch.allclose(left.joints, right.joints @ M, atol=1e-10)


def test_gradients_flow_to_all_inputs(mano_dir):
    model = HandModel.from_mano(mano_dir, "right")
    go, hp, betas = (torch.from_numpy(a).requires_grad_() for a in random_params(4, B=1))
    out = model(go, hp, betas)
    (out.vertices.square().sum() + out.joints.square().sum()).backward()
    for t in (go, hp, betas):
        assert torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0


def test_synthetic_files_are_deterministic_and_legacy_style(tmp_path):
    a = write_synthetic_mano(tmp_path / "a", seed=7)
    b = write_synthetic_mano(tmp_path / "b", seed=7)
    c = write_synthetic_mano(tmp_path / "c", seed=8)
    raw = (a / "MANO_RIGHT.pkl").read_bytes()
    assert raw == (b / "MANO_RIGHT.pkl").read_bytes() and raw != (c / "MANO_RIGHT.pkl").read_bytes()
    assert raw[:2] == b"\x80\x02"  # protocol 2
    assert b"cscipy.sparse.csc\ncsc_matrix\n" in raw and b"cnumpy.core.multiarray\n_reconstruct\n" in raw
    data = load_mano_pickle(a / "MANO_RIGHT.pkl")
    for key in ("J", "hands_components", "hands_mean", "hands_coeffs", "bs_style", "bs_type"):
        assert key in data
    assert np.allclose(data["J_regressor"].sum(1), 1.0)
    assert np.allclose(data["weights"].sum(1), 1.0)
    assert np.allclose(data["J"], data["J_regressor"] @ data["v_template"])


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned > /dev/null",))


def test_restricted_unpickler_refuses_code(tmp_path):
    path = tmp_path / "MANO_RIGHT.pkl"
    path.write_bytes(pickle.dumps({"v_template": _Evil()}, protocol=2))
    with pytest.raises(HandModelError, match=r"refusing to load global (posix|os)\.system"):
        load_mano_pickle(path)
    path.write_bytes(pickle.dumps({"x": pickle.loads}, protocol=2))
    with pytest.raises(HandModelError, match=r"_?pickle\.loads"):
        HandModel.from_mano(path, "right")


def test_loads_pickle_with_chumpy_objects(tmp_path, mano_dir, monkeypatch):
    data = load_mano_pickle(mano_dir / "MANO_RIGHT.pkl")

    # A stand-in chumpy: classes pickled as chumpy.ch.Ch / chumpy.reordering.Select with the
    # attribute names the real objects store.
    ch_mod, reo_mod = types.ModuleType("chumpy.ch"), types.ModuleType("chumpy.reordering")

    class Ch:
        def __init__(self, x):
            self.x = x

    class Select:
        def __init__(self, a, idxs, preferred_shape):
            self.a, self.idxs, self.preferred_shape = a, idxs, preferred_shape

    Ch.__module__, Select.__module__ = "chumpy.ch", "chumpy.reordering"
    Ch.__qualname__, Select.__qualname__ = "Ch", "Select"
    ch_mod.Ch, reo_mod.Select = Ch, Select
    monkeypatch.setitem(sys.modules, "chumpy", types.ModuleType("chumpy"))
    monkeypatch.setitem(sys.modules, "chumpy.ch", ch_mod)
    monkeypatch.setitem(sys.modules, "chumpy.reordering", reo_mod)
    flat = data["shapedirs"].ravel()
    perm = np.random.default_rng(0).permutation(flat.size)
    inverse = np.argsort(perm)
    payload = dict(data)
    payload["shapedirs"] = Select(Ch(flat[perm]), inverse, data["shapedirs"].shape)  # a.ravel()[idxs]
    payload["v_template"] = Ch(data["v_template"])
    raw = pickle.dumps(payload, protocol=2)
    assert b"cchumpy.ch\nCh\n" in raw and b"cchumpy.reordering\nSelect\n" in raw
    monkeypatch.delitem(sys.modules, "chumpy.ch")
    monkeypatch.delitem(sys.modules, "chumpy.reordering")
    monkeypatch.delitem(sys.modules, "chumpy")
    (tmp_path / "MANO_RIGHT.pkl").write_bytes(raw)
    loaded = load_mano_pickle(tmp_path / "MANO_RIGHT.pkl")
    assert isinstance(loaded["shapedirs"], np.ndarray)
    assert np.array_equal(loaded["shapedirs"], data["shapedirs"])
    assert np.array_equal(loaded["v_template"], data["v_template"])
    model = HandModel.from_mano(tmp_path, "right")
    assert np.allclose(model.canonical_joints(), HandModel.from_mano(mano_dir, "right").canonical_joints())


def test_plain_python3_pickle_loads(tmp_path, mano_dir):
    data = load_mano_pickle(mano_dir / "MANO_RIGHT.pkl")
    (tmp_path / "re_saved.pkl").write_bytes(pickle.dumps(data, protocol=pickle.HIGHEST_PROTOCOL))
    model = HandModel.from_mano(tmp_path / "re_saved.pkl", "right")
    assert np.allclose(model.canonical_joints(), HandModel.from_mano(mano_dir, "right").canonical_joints())


def test_left_shapedirs_fix_triggers_only_on_buggy_pair(tmp_path, mano_dir, caplog):
    right = load_mano_pickle(mano_dir / "MANO_RIGHT.pkl")
    good_left = load_mano_pickle(mano_dir / "MANO_LEFT.pkl")
    assert fix_left_shapedirs(dict(good_left), right) is False
    buggy = dict(good_left)
    buggy["shapedirs"] = good_left["shapedirs"].copy()
    buggy["shapedirs"][:, 0, :] *= -1  # what the official MANO_LEFT.pkl ships
    fixed = dict(buggy)
    assert fix_left_shapedirs(fixed, right) is True
    assert np.array_equal(fixed["shapedirs"], good_left["shapedirs"])

    # Through the loader: the buggy pair logs the fix and ends up equal to the good model.
    bad_dir = tmp_path / "bad"
    bad_dir.mkdir()
    (bad_dir / "MANO_RIGHT.pkl").write_bytes((mano_dir / "MANO_RIGHT.pkl").read_bytes())
    (bad_dir / "MANO_LEFT.pkl").write_bytes(pickle.dumps(buggy, protocol=2))
    with caplog.at_level(logging.INFO, logger="vidihand.hand_model"):
        caplog.clear()
        HandModel.from_mano(mano_dir, "left")
        assert not any("shapedirs" in r.message for r in caplog.records)
        left = HandModel.from_mano(bad_dir, "left")
        assert any("negated" in r.message and "MANO_LEFT.pkl" in r.message for r in caplog.records)
    go, hp, betas = (torch.from_numpy(a) for a in random_params(5))
    good = HandModel.from_mano(mano_dir, "left")
    assert torch.allclose(left(go, hp, betas).vertices, good(go, hp, betas).vertices)


def test_bad_files_get_clear_errors(tmp_path, mano_dir):
    with pytest.raises(HandModelError, match="not found"):
        HandModel.from_mano(tmp_path, "right")
    with pytest.raises(HandModelError, match="asked for the left hand"):
        HandModel.from_mano(mano_dir / "MANO_RIGHT.pkl", "left")
    data = load_mano_pickle(mano_dir / "MANO_RIGHT.pkl")
    del data["posedirs"]
    (tmp_path / "MANO_RIGHT.pkl").write_bytes(pickle.dumps(data))
    with pytest.raises(HandModelError, match="'posedirs' missing"):
        HandModel.from_mano(tmp_path, "right")
    (tmp_path / "MANO_RIGHT.pkl").write_bytes(b"\x80\x02garbage")
    with pytest.raises(HandModelError, match="not a readable MANO pickle"):
        HandModel.from_mano(tmp_path, "right")
    with pytest.raises(ValueError, match="side"):
        HandModel.from_mano(mano_dir, "both")


def test_synthetic_mesh_is_a_consistently_oriented_hand_surface(mano_dir):
    data = load_mano_pickle(mano_dir / "MANO_RIGHT.pkl")
    f = data["f"].astype(np.int64)
    assert f.min() == 0 and f.max() == 777 and len(np.unique(f)) == 778
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    as_set = set(map(tuple, directed.tolist()))
    assert len(as_set) == len(directed)  # no directed edge twice: manifold and consistently wound
    boundary = [e for e in as_set if (e[1], e[0]) not in as_set]
    assert len(boundary) == 12  # one open loop, the wrist (MANO's own is open there too)
    v = data["v_template"] - data["v_template"].mean(0)
    volume = np.einsum("ij,ij->", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])) / 6
    assert 1e-4 < volume < 1e-3  # outward normals; a hand is a few hundred cm^3
    left = load_mano_pickle(mano_dir / "MANO_LEFT.pkl")
    vl = left["v_template"] - left["v_template"].mean(0)
    fl = left["f"].astype(np.int64)
    assert np.isclose(np.einsum("ij,ij->", vl[fl[:, 0]], np.cross(vl[fl[:, 1]], vl[fl[:, 2]])) / 6, volume)


def test_mirror_model_round_trip(mano_dir):
    right = load_mano_pickle(mano_dir / "MANO_RIGHT.pkl")
    back = mirror_model(mirror_model(right))
    for key in ("v_template", "shapedirs", "posedirs", "J", "hands_mean", "f"):
        assert np.array_equal(back[key], right[key])
