"""The smplx-convention npz (vidihand/motion/npz.py): smplx.MANO on the synthetic MANO pair gives our vertices."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from motion_fixtures import ABSENT, CAMERA, MISSING, posed_table, synthetic_models, table_rows

from cache_schema import tables
from vidihand.motion.npz import write_npz
from vidihand.motion.tracks import hand_tracks

smplx = pytest.importorskip("smplx", reason="smplx (the test extra) is not installed")


def test_smplx_mano_reproduces_our_vertices_from_the_npz(tmp_path):
    folder = tmp_path / "mano"
    models = synthetic_models(folder)  # smplx reads the same MANO_RIGHT.pkl / MANO_LEFT.pkl
    times = np.arange(10) / 24.0
    table = posed_table(models, 10, seed=4, times=times)
    data = np.load(write_npz(tmp_path / "hands.npz", hand_tracks(table, 0.5), models, CAMERA))
    assert bool(data["flat_hand_mean"])
    np.testing.assert_array_equal(data["frames"], np.arange(10))
    np.testing.assert_allclose(data["times"], times)
    np.testing.assert_allclose(data["camera_K"], [520.0, 500.0, 300.0, 250.0])
    vertices = tables.hand_array(table, "vertices")
    for side in ("left", "right"):
        present = [t for t in range(10) if t not in ABSENT[side] and t not in MISSING[side]]
        np.testing.assert_array_equal(np.flatnonzero(data[f"{side}_present"]), present)
        mano = smplx.MANO(
            str(folder),
            is_rhand=side == "right",
            use_pca=False,
            flat_hand_mean=True,
            batch_size=10,
            dtype=torch.float64,
        )
        out = mano(
            **{k: torch.from_numpy(data[f"{side}_{k}"].astype(np.float64)) for k in ("global_orient", "hand_pose")},
            betas=torch.from_numpy(data[f"{side}_betas"].astype(np.float64)),
            transl=torch.from_numpy(data[f"{side}_transl"].astype(np.float64)),
        )
        rows = table_rows(table, side)
        got = out.vertices.detach().numpy()
        for t, row in rows.items():  # every row, present or not: its parameters are its own
            assert np.abs(got[t] - vertices[row]).max() < 1e-5, (side, t)
        np.testing.assert_allclose(
            data[f"{side}_wrist"][list(rows)], tables.hand_array(table, "joints3d")[list(rows.values()), 0], atol=1e-6
        )
