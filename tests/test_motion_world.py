"""The world frame (vidihand/motion/world.py): a camera moving around a still hand gives still world joints;
gaps and the ends of a trajectory are flagged, never extrapolated; TUM and Aria MPS files are read as written."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
import torch
from motion_fixtures import accessor_array, evaluate_mesh, node_named, synthetic_models, validate

from cache_schema import tables
from vidihand.hands.geometry import axis_angle_to_matrix
from vidihand.motion import write_motion_files
from vidihand.motion.bvh import read_bvh
from vidihand.motion.rotations import matrix_to_quaternion_xyzw, quaternion_xyzw_to_matrix
from vidihand.motion.skeleton import OPENCV_TO_YUP
from vidihand.motion.world import (
    WORLD_VALID,
    Trajectory,
    poses_at,
    read_aria_trajectory,
    read_tum,
    slerp,
    with_world_columns,
)


def orbit(times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world poses of a camera circling the origin at 0.5 m, looking at it (OpenCV axes)."""
    theta = 0.8 * times
    centre = np.stack([0.5 * np.cos(theta), 0.5 * np.sin(theta), 0.2 + 0.05 * np.sin(2 * times)], -1)
    z = -centre / np.linalg.norm(centre, axis=-1, keepdims=True)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-1), centre  # R_wc columns = the camera's axes in the world


def write_tum(path, times, R, t):
    q = matrix_to_quaternion_xyzw(R)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    lines += [" ".join(f"{v:.9f}" for v in (s, *p, *qq)) for s, p, qq in zip(times, t, q)]
    path.write_text("\n".join(lines) + "\n")
    return path


def still_hand_table(models, frame_times):
    """Both hands still in the world, seen by the orbiting camera: the camera-frame table infer would write."""
    rng = np.random.default_rng(11)
    R_wc, c = orbit(frame_times)
    rows = {
        k: [] for k in ("segment_id", "frame", "side", "joints3d", "vertices", "global_orient", "hand_pose", "betas")
    }
    truth = {}
    for side, wrist_w in (("left", [0.05, 0.0, 0.0]), ("right", [-0.05, 0.02, 0.0])):
        go_w = axis_angle_to_matrix(rng.normal(size=3))
        hp = axis_angle_to_matrix(rng.normal(scale=0.4, size=(15, 3)))
        betas = rng.normal(size=10)
        T = len(frame_times)
        go_c = np.swapaxes(R_wc, 1, 2) @ go_w  # R_cw · R_w
        wrist_c = np.einsum("trc,tr->tc", R_wc, np.asarray(wrist_w) - c)  # R_cw (p_w − c)
        out = models[side](
            torch.from_numpy(go_c),
            torch.from_numpy(np.tile(hp, (T, 1, 1, 1))),
            torch.from_numpy(np.tile(betas, (T, 1))),
        )
        still = models[side](torch.from_numpy(go_w[None]), torch.from_numpy(hp[None]), torch.from_numpy(betas[None]))
        truth[side] = still.joints[0].numpy() + wrist_w
        truth[f"{side}_vertices"] = still.vertices[0].numpy() + wrist_w
        for k in range(T):
            rows["segment_id"].append("orbit")
            rows["frame"].append(k)
            rows["side"].append(side)
            rows["joints3d"].append(out.joints[k].numpy() + wrist_c[k])
            rows["vertices"].append(out.vertices[k].numpy() + wrist_c[k])
            rows["global_orient"].append(go_c[k])
            rows["hand_pose"].append(hp)
            rows["betas"].append(betas)
    table = tables.hands_table(**rows)
    frame = np.asarray(table.column("frame"), dtype=np.int64)
    return table.append_column("time_s", pa.array(frame_times[frame])), truth


def test_a_camera_moving_around_a_still_hand_gives_still_world_joints(tmp_path):
    models = synthetic_models(tmp_path / "mano")
    frame_times = np.arange(60) / 30.0 + 0.004  # between the trajectory's samples: interpolated
    table, truth = still_hand_table(models, frame_times)
    samples = np.arange(-6, 130) / 60.0
    trajectory = read_tum(write_tum(tmp_path / "traj.txt", samples, *orbit(samples)))
    world = with_world_columns(table, trajectory)
    assert world.column(WORLD_VALID).to_pylist() == [True] * len(world)
    joints_w = tables.hand_array(world.select(["joints3d_world"]).rename_columns(["joints3d"]), "joints3d")
    joints_c = tables.hand_array(table, "joints3d")
    sides = np.asarray(table.column("side").to_pylist())
    for side in ("left", "right"):
        mine = joints_w[sides == side]
        assert np.abs(mine - truth[side]).max() < 1e-3  # still in the world, within 1 mm
        # while in the camera frame the hand moves and turns (the camera goes 1.6 rad round it)
        assert np.ptp(joints_c[sides == side], axis=0).max() > 0.04
        go = tables.hand_array(table, "global_orient")[sides == side]
        assert np.arccos((np.trace(go[0].T @ go[-1]) - 1) / 2) > 1.0
    assert world.column_names[: len(table.column_names)] == table.column_names  # camera-frame columns kept


def test_frames_outside_the_trajectory_or_in_its_gaps_are_flagged(tmp_path):
    samples = np.arange(0, 61) / 30.0  # 0 … 2 s at 30 Hz
    samples = samples[(samples < 0.8) | (samples > 1.3)]  # a gap of half a second
    trajectory = read_tum(write_tum(tmp_path / "gap.txt", samples, *orbit(samples)))
    frame_times = np.arange(-3, 70) / 30.0 + 0.01
    R, t, valid = poses_at(trajectory, frame_times)
    last_before, first_after = samples[samples < 0.8].max(), samples[samples > 1.3].min()
    expected = (frame_times >= 0) & (frame_times <= 2.0) & ~((frame_times > last_before) & (frame_times < first_after))
    np.testing.assert_array_equal(valid, expected)
    assert (~valid).sum() > 15  # the gap and both ends
    R_true, t_true = orbit(frame_times[valid])
    np.testing.assert_allclose(t[valid], t_true, atol=1e-4)
    np.testing.assert_allclose(R[valid], R_true, atol=1e-4)
    np.testing.assert_array_equal(R[~valid], np.broadcast_to(np.eye(3), R[~valid].shape))
    _, _, shifted = poses_at(trajectory, frame_times, offset_s=1.0)  # the video starts 1 s into the trajectory
    assert not shifted[frame_times + 1.0 > 2.0].any() and shifted[(frame_times > 0.31) & (frame_times < 0.79)].all()


def test_slerp_goes_along_the_shortest_arc():
    Rz = axis_angle_to_matrix(np.array([[0.0, 0.0, np.pi / 2]]))
    half = slerp(np.eye(3)[None], Rz, np.array([0.5]))
    np.testing.assert_allclose(half[0], axis_angle_to_matrix(np.array([0.0, 0.0, np.pi / 4])), atol=1e-12)
    np.testing.assert_allclose(slerp(Rz, Rz, np.array([0.3]))[0], Rz[0], atol=1e-12)


def test_aria_trajectory_is_device_poses_turned_into_the_cameras(tmp_path):
    samples = np.arange(10) / 10.0
    R_wd, t_wd = orbit(samples)
    q = matrix_to_quaternion_xyzw(R_wd)
    header = "graph_uid,tracking_timestamp_us,utc_timestamp_ns,tx_world_device,ty_world_device,tz_world_device,"
    header += "qx_world_device,qy_world_device,qz_world_device,qw_world_device,quality_score"
    lines = [header] + [
        ",".join(["g0", str(int(round(s * 1e6)) + 5_000_000), "0", *(f"{v:.9f}" for v in (*p, *qq)), "1.0"])
        for s, p, qq in zip(samples, t_wd, q)
    ]
    (tmp_path / "closed_loop_trajectory.csv").write_text("\n".join(lines) + "\n")
    T_dc = np.eye(4)
    T_dc[:3, :3] = axis_angle_to_matrix(np.array([0.1, -0.2, 0.3]))
    T_dc[:3, 3] = [0.01, -0.02, 0.005]
    trajectory = read_aria_trajectory(tmp_path / "closed_loop_trajectory.csv", device_to_camera=T_dc)
    np.testing.assert_allclose(trajectory.times, samples + 5.0)
    np.testing.assert_allclose(trajectory.rotations, R_wd @ T_dc[:3, :3], atol=1e-8)
    np.testing.assert_allclose(trajectory.translations, np.einsum("nrc,c->nr", R_wd, T_dc[:3, 3]) + t_wd, atol=1e-8)
    (tmp_path / "bad.csv").write_text("t,x\n0,1\n")
    with pytest.raises(ValueError, match="not an Aria MPS trajectory"):
        read_aria_trajectory(tmp_path / "bad.csv")


def test_tum_problems_are_named(tmp_path):
    (tmp_path / "short.txt").write_text("0 1 2 3 0 0 0\n")
    with pytest.raises(ValueError, match=r"short.txt:1: a TUM line has 8 numbers"):
        read_tum(tmp_path / "short.txt")
    (tmp_path / "twice.txt").write_text("0 0 0 0 0 0 0 1\n0 1 0 0 0 0 0 1\n")
    with pytest.raises(ValueError, match="two poses at time 0.0"):
        read_tum(tmp_path / "twice.txt")
    assert isinstance(read_tum(write_tum(tmp_path / "one.txt", [0.0], np.eye(3)[None], np.zeros((1, 3)))), Trajectory)


def test_world_frame_files_show_the_still_hand_and_the_moving_camera(tmp_path):
    import pygltflib as gl

    models = synthetic_models(tmp_path / "mano")
    frame_times = np.arange(30) / 30.0 + 0.004
    table, truth = still_hand_table(models, frame_times)
    samples = np.arange(-6, 55) / 60.0  # ends at 0.9 s: the last frames have no pose
    trajectory = read_tum(write_tum(tmp_path / "traj.txt", samples, *orbit(samples)))
    camera = {"fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}
    out = tmp_path / "out"
    written = write_motion_files(table, camera, out, ["glb", "bvh", "npz"], models, trajectory=trajectory)
    assert written[-4:] == ["hands_world.glb", "hands_world_left.bvh", "hands_world_right.bvh", "hands_world.npz"]
    path = out / "hands_world.glb"
    report = validate(path)
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0, report["issues"]
    doc = gl.GLTF2().load(str(path))
    posed = frame_times <= samples[-1]
    for side in ("left", "right"):
        expected = truth[f"{side}_vertices"] @ OPENCV_TO_YUP.T
        for k in (0, 13, 26):  # the hand does not move in the world
            assert np.abs(evaluate_mesh(doc, node_named(doc, f"{side}_hand"), k) - expected).max() < 1e-3
        scale = [c for c in doc.animations[0].channels if c.target.path == "scale"]
        assert len(scale) == 2  # one per wrist; frames without a pose are hidden
    (animation,) = doc.animations
    cam = node_named(doc, "video_camera")
    channels = {c.target.path: c for c in animation.channels if c.target.node == cam}
    q = accessor_array(doc, animation.samplers[channels["rotation"].sampler].output)
    t = accessor_array(doc, animation.samplers[channels["translation"].sampler].output)
    R_true, t_true = orbit(frame_times[posed])
    np.testing.assert_allclose(quaternion_xyzw_to_matrix(q[posed]), OPENCV_TO_YUP @ R_true @ OPENCV_TO_YUP, atol=1e-4)
    np.testing.assert_allclose(t[posed], t_true @ OPENCV_TO_YUP.T, atol=1e-4)
    npz = np.load(out / "hands_world.npz")
    np.testing.assert_array_equal(npz["camera_valid"], posed)
    np.testing.assert_array_equal(npz["right_present"], posed)
    wrist = npz["left_wrist"][posed]
    assert np.abs(wrist - wrist[0]).max() < 1e-3  # still
    bvh = read_bvh(out / "hands_world_left.bvh")
    assert np.abs(bvh.positions(0)[posed] - truth["left"][0] @ OPENCV_TO_YUP.T).max() < 1e-3


def test_infer_finds_each_videos_trajectory_by_its_rule(tmp_path):
    """`infer.camera_poses`: null = sidecars (beside a video, inside a frame folder), a folder of
    {video}.tum/.txt/.csv, or a mapping {video: file or spec}; a named file that is absent is an error."""
    from vidihand.motion.camera_poses import CameraPoses, camera_poses_for, read_camera_poses

    clips = tmp_path / "clips"
    (clips / "frames").mkdir(parents=True)
    for name in ("a.mp4", "b.mp4", "c.mp4"):
        (clips / name).write_bytes(b"")
    write_tum(clips / "a.tum", [0.0, 1.0], np.tile(np.eye(3), (2, 1, 1)), np.zeros((2, 3)))
    (clips / "b.trajectory.csv").write_text("x")
    (clips / "frames" / "closed_loop_trajectory.csv").write_text("x")
    assert camera_poses_for(None, "a", clips / "a.mp4") == CameraPoses(str(clips / "a.tum"))
    assert camera_poses_for(None, "b", clips / "b.mp4").path == str(clips / "b.trajectory.csv")
    assert camera_poses_for(None, "frames", clips / "frames").path.endswith("frames/closed_loop_trajectory.csv")
    assert camera_poses_for(None, "c", clips / "c.mp4") is None
    poses = tmp_path / "poses"
    poses.mkdir()
    (poses / "c.txt").write_text("0 0 0 0 0 0 0 1\n")
    assert camera_poses_for(str(poses), "c", clips / "c.mp4").path == str(poses / "c.txt")
    assert camera_poses_for(str(poses), "a", clips / "a.mp4") is None  # the folder rules: no sidecar fallback
    spec = {"path": str(poses / "c.txt"), "offset_s": 2.5, "device_to_camera": np.eye(4).tolist()}
    got = camera_poses_for({"c": spec}, "c", clips / "c.mp4")
    assert got.offset_s == 2.5 and got.device_to_camera == tuple(map(tuple, np.eye(4))) and got.max_gap_s is None
    assert camera_poses_for({"c": spec}, "a", clips / "a.mp4") is None
    with pytest.raises(ValueError, match=r"infer.camera_poses.c: .*gone.tum is not a file"):
        camera_poses_for({"c": str(tmp_path / "gone.tum")}, "c", clips / "c.mp4")
    with pytest.raises(ValueError, match=r"infer.camera_poses.c.device_to_camera must be a 4 x 4"):
        camera_poses_for({"c": {"path": spec["path"], "device_to_camera": [[1, 0], [0, 1]]}}, "c", clips / "c.mp4")
    with pytest.raises(ValueError, match=r"infer.camera_poses=.*: not a folder"):
        camera_poses_for(str(clips / "a.tum"), "a", clips / "a.mp4")
    assert isinstance(read_camera_poses(CameraPoses(str(clips / "a.tum"))), Trajectory)


def test_infers_world_frame_still_hand_moving_camera_and_a_gap_flagged(tmp_path):
    """What infer does with a video's trajectory (`camera_poses.WorldFrame`): a camera circling a
    hand that is still in the world, its TUM file with a gap: the world joints are still (< 1 mm),
    the camera-frame ones move, the frames in the gap are flagged (null world columns, listed as
    frame ranges for summary.json), and the world-frame files are written beside the camera ones."""
    from vidihand.motion.camera_poses import CameraPoses, WorldFrame

    models = synthetic_models(tmp_path / "mano")
    frame_times = np.arange(45) / 30.0 + 0.004
    table, truth = still_hand_table(models, frame_times)
    samples = np.arange(0, 91) / 60.0
    samples = samples[(samples < 0.5) | (samples > 0.9)]  # no pose between 0.5 and 0.9 s
    path = write_tum(tmp_path / "orbit.tum", samples, *orbit(samples))
    trajectory = WorldFrame(CameraPoses(str(path)).as_dict())  # as infer_item: read once, rows, files, summary
    world, motion = trajectory.columns(table), trajectory.motion_files()
    summary = trajectory.coverage(np.arange(len(frame_times)), frame_times)
    frame = np.asarray(table.column("frame"), dtype=np.int64)
    in_gap = (frame_times > samples[samples < 0.5].max()) & (frame_times < samples[samples > 0.9].min())
    assert in_gap.sum() >= 10 and frame_times[-1] < samples[-1]
    np.testing.assert_array_equal(world.column(WORLD_VALID).to_numpy(), ~in_gap[frame])
    gap = np.flatnonzero(in_gap)
    assert summary["frames_without_pose"] == [[int(gap[0]), int(gap[-1])]] and summary["format"] == "tum"
    assert summary["frames_with_pose"] == len(frame_times) - len(gap)
    joints_w = world.column("joints3d_world").to_pylist()
    sides = np.asarray(table.column("side").to_pylist())
    joints_c = tables.hand_array(table, "joints3d")
    for side in ("left", "right"):
        rows = np.flatnonzero(sides == side)
        posed = [r for r in rows if not in_gap[frame[r]]]
        still = np.array([joints_w[r] for r in posed]).reshape(-1, 21, 3)
        assert np.abs(still - truth[side]).max() < 1e-3  # still in the world, within 1 mm
        assert np.ptp(joints_c[rows], axis=0).max() > 0.04  # moving in the camera's
        assert all(joints_w[r] is None for r in rows if in_gap[frame[r]])
    assert world.select(table.column_names).equals(table)  # the camera-frame columns unchanged
    camera = {"fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}
    written = write_motion_files(world, camera, tmp_path / "out", ["npz"], models, **motion)
    assert written == ["hands.npz", "hands_world.npz"]
    npz = np.load(tmp_path / "out" / "hands_world.npz")
    np.testing.assert_array_equal(npz["camera_valid"], ~in_gap)
