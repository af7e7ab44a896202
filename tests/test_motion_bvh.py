"""The BVH export (vidihand/motion/bvh.py): its reader against a hand-written file, then the table's rotations back."""

from __future__ import annotations

import numpy as np
import pytest
from motion_fixtures import MISSING, posed_table, synthetic_models, table_rows

from cache_schema import tables
from vidihand.conventions import MANO_PARENTS, MANO_TO_OPENPOSE
from vidihand.motion.bvh import read_bvh, write_bvh
from vidihand.motion.skeleton import JOINT_NAMES, OPENCV_TO_YUP, rest_joints
from vidihand.motion.tracks import hand_tracks

HAND_WRITTEN = """HIERARCHY
ROOT hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT arm
  {
    OFFSET 1 0 0
    CHANNELS 3 Xrotation Yrotation Zrotation
    End Site
    {
      OFFSET 0 1 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.04
1 2 3 90 0 0 0 0 0
0 0 0 0 90 0 0 0 45
"""


def test_the_reader_reads_a_hand_written_file(tmp_path):
    (tmp_path / "two.bvh").write_text(HAND_WRITTEN)
    motion = read_bvh(tmp_path / "two.bvh")
    assert [(j.name, j.parent) for j in motion.joints] == [("hips", -1), ("arm", 0)]
    assert motion.frame_time == 0.04
    np.testing.assert_array_equal(motion.joints[1].offset, [1, 0, 0])
    np.testing.assert_array_equal(motion.joints[1].end_site, [0, 1, 0])
    np.testing.assert_array_equal(motion.positions(0), [[1, 2, 3], [0, 0, 0]])
    np.testing.assert_array_equal(motion.positions(1), [[1, 0, 0], [1, 0, 0]])  # no position channels: its offset
    root, arm = motion.local_rotations(0), motion.local_rotations(1)
    np.testing.assert_allclose(root[0], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)  # Zrotation 90
    np.testing.assert_allclose(root[1], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)  # Xrotation 90
    c = np.sqrt(0.5)
    np.testing.assert_allclose(arm[1], [[c, -c, 0], [c, c, 0], [0, 0, 1]], atol=1e-12)  # Zrotation 45
    np.testing.assert_allclose(arm[0], np.eye(3), atol=1e-12)
    # the arm's end in frame 0: (1, 2, 3) + R_z(90)·(1, 0, 0) = (1, 3, 3)
    np.testing.assert_allclose(motion.positions(0)[0] + root[0] @ motion.joints[1].offset, [1, 3, 3])
    (tmp_path / "short.bvh").write_text(HAND_WRITTEN.rsplit("\n", 2)[0])
    with pytest.raises(ValueError, match="9 motion values, expected 2 frames × 9 channels"):
        read_bvh(tmp_path / "short.bvh")


@pytest.mark.parametrize("side", ["left", "right"])
def test_bvh_carries_the_tables_rotations_and_wrist(tmp_path, side):
    models = synthetic_models(tmp_path / "mano")
    table = posed_table(models, 8, seed=5, constant_betas=True, times=np.arange(8) / 25.0)
    track = hand_tracks(table, 0.5)[side]
    motion = read_bvh(write_bvh(tmp_path / f"{side}.bvh", track, models[side]))
    names = [j.name for j in motion.joints]
    assert sorted(names) == sorted(f"{side}_{n}" for n in JOINT_NAMES)
    mano = [names.index(f"{side}_{n}") for n in JOINT_NAMES]  # BVH index of each MANO joint
    assert [motion.joints[mano[j]].parent for j in range(1, 16)] == [mano[p] for p in MANO_PARENTS[1:]]
    assert motion.frame_time == pytest.approx(0.04)
    assert sum(j.end_site is not None for j in motion.joints) == 5

    rows = table_rows(table, side)
    frames = [t for t in range(8) if t not in MISSING[side]]
    go = tables.hand_array(table, "global_orient")[[rows[t] for t in frames]]
    hp = tables.hand_array(table, "hand_pose")[[rows[t] for t in frames]]
    joints = tables.hand_array(table, "joints3d")[[rows[t] for t in frames]]
    np.testing.assert_allclose(motion.local_rotations(mano[0])[frames], OPENCV_TO_YUP @ go, atol=1e-6)
    for j in range(1, 16):
        np.testing.assert_allclose(motion.local_rotations(mano[j])[frames], hp[:, j - 1], atol=1e-6)
    np.testing.assert_allclose(motion.positions(mano[0])[frames], joints[:, 0] @ OPENCV_TO_YUP.T, atol=1e-7)

    # With one shape over the video the bones are MANO's own: forward kinematics gives its 16 joints
    world = {}
    for j in range(16):
        R, p = motion.local_rotations(mano[j]), motion.positions(mano[j])
        if j:
            pR, pp = world[MANO_PARENTS[j]]
            R, p = pR @ R, pp + np.einsum("trc,c->tr", pR, motion.joints[mano[j]].offset)
        world[j] = (R, p)
    fk = np.stack([world[j][1] for j in range(16)], axis=1)[frames] @ OPENCV_TO_YUP.T  # back to the camera
    ours = joints[:, [MANO_TO_OPENPOSE.index(j) for j in range(16)]]
    assert np.abs(fk - ours).max() < 1e-6
    bind = rest_joints(models[side], track.reference_betas())
    np.testing.assert_allclose(motion.joints[mano[4]].offset, bind[4] - bind[0], atol=1e-8)
