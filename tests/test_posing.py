"""The MANO posing steps the dataset adapters share (vidihand.hands.posing), against direct computations
(PCA → pose is pinned in test_source_hot3d.py)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from vidihand.hands.mano import load_mano_pickle
from vidihand.hands.posing import rest_wrist, rest_wrist_basis, world_to_camera
from vidihand.hands.synthetic import write_synthetic_mano


def test_rest_wrist_is_the_regressed_wrist_of_the_shaped_template(tmp_path):
    raw = load_mano_pickle(write_synthetic_mano(tmp_path) / "MANO_RIGHT.pkl")
    J, v, S = (np.asarray(raw[k], np.float64) for k in ("J_regressor", "v_template", "shapedirs"))
    betas = np.random.default_rng(0).normal(size=(4, 10))
    shaped = v + np.einsum("vcs,ns->nvc", S, betas)  # smplx's shaped template, per sample
    expected = np.einsum("v,nvc->nc", J[0], shaped)
    got = rest_wrist(*rest_wrist_basis(J, v, S), betas)
    assert got.shape == (4, 3) and np.allclose(got, expected, rtol=0, atol=1e-12)
    assert not np.allclose(got[0], got[1])  # the shape moves the wrist


def test_world_to_camera_carries_every_point_of_the_hand_frame():
    rng = np.random.default_rng(1)
    orient = Rotation.random(5, random_state=2).as_matrix()
    wrist = rng.normal(size=(5, 3))
    R, t = Rotation.random(5, random_state=3).as_matrix(), rng.normal(size=(5, 3))
    orient_cam, wrist_cam = world_to_camera(orient, wrist, R, t)
    x = rng.normal(size=3)  # a point fixed to the hand
    world = np.einsum("nij,j->ni", orient, x) + wrist
    camera = np.einsum("nij,nj->ni", R, world) + t  # X_cam = R X_world + t
    assert np.allclose(np.einsum("nij,j->ni", orient_cam, x) + wrist_cam, camera, atol=1e-12)
