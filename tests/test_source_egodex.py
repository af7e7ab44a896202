"""EgoDex source: HDF5 + mp4 episodes in the real layout, decoded through the real CLI.

Each fixture episode stores world-frame ARKit joint transforms of both hands (69 datasets like the
real files) and a camera→world transform per frame; its video has a white disc at the projection of
each wrist. After decode, the camera-frame wrist projected with the cameras-table intrinsics must
land on its disc, and every OpenPose joint must be the ARKit joint the mapping names.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from helpers import run_cli
from scipy.spatial.transform import Rotation

from cache_schema import artifact as art
from cache_schema import tables
from cache_schema.segments import SegmentStore
from vidihand.sources.base import SourceError
from vidihand.sources.egodex import OPENPOSE_JOINTS, EgoDexSource, confident_frames

T = 5  # frames per segment in these tests
W, H = 192, 108  # 1/10 of EgoDex's 1920x1080
FINGERS = ("Index", "Middle", "Ring", "Little")
NAMES = ["camera", "hip", *[f"spine{i}" for i in range(1, 8)], *[f"neck{i}" for i in range(1, 5)]]
for _s in ("left", "right"):
    NAMES += [
        f"{_s}{j}"
        for j in (
            "Shoulder",
            "Arm",
            "Forearm",
            "Hand",
            "ThumbKnuckle",
            "ThumbIntermediateBase",
            "ThumbIntermediateTip",
            "ThumbTip",
        )
    ]
    NAMES += [
        f"{_s}{f}Finger{p}"
        for f in FINGERS
        for p in ("Metacarpal", "Knuckle", "IntermediateBase", "IntermediateTip", "Tip")
    ]
assert len(NAMES) == 69


def write_episode(
    task: Path,
    index: int,
    frames: int,
    seed: int,
    K: np.ndarray | None,
    low_conf=None,
    video_frames: int | None = None,
    drop: str | None = None,
) -> dict:
    """Write `index.hdf5` + `index.mp4`; return the camera-frame (OpenCV) position of every joint per frame."""
    rng = np.random.default_rng(seed)
    task.mkdir(parents=True, exist_ok=True)
    offsets = {n: rng.uniform(-0.05, 0.05, 3) * [1, 1, 0.3] for n in NAMES}  # distinct per joint
    cam_pos, transforms, cam_to_world = {n: [] for n in NAMES}, {n: [] for n in NAMES}, []
    for t in range(frames):
        T_cw = np.eye(4)
        T_cw[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.4, size=3)).as_matrix()
        T_cw[:3, 3] = rng.normal(scale=0.8, size=3) + [0, 1.1, 0]
        cam_to_world.append(T_cw)
        for n in NAMES[1:]:
            side_x = -0.08 if n.startswith("left") else 0.08 if n.startswith("right") else 0.0
            p = np.array([side_x, -0.02 + 0.01 * t, 0.4]) + (0 if n.endswith("Hand") else offsets[n])
            pose = np.eye(4)
            pose[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
            pose[:3, 3] = T_cw[:3, :3] @ p + T_cw[:3, 3]
            cam_pos[n].append(p)
            transforms[n].append(pose)
    transforms["camera"] = cam_to_world
    with h5py.File(task / f"{index}.hdf5", "w") as f:
        f["camera/intrinsic"] = np.zeros((0, 3), np.float32) if K is None else K.astype(np.float32)
        for n in NAMES:
            if n == drop:
                continue
            f[f"transforms/{n}"] = np.asarray(transforms[n], np.float32)
            if n != "camera":
                conf = np.full(frames, 0.9, np.float32)
                for t, tracked in (low_conf or {}).items():  # the first `tracked` OpenPose joints stay tracked
                    if n.startswith("right"):
                        op = OPENPOSE_JOINTS.index(n[5:]) if n[5:] in OPENPOSE_JOINTS else 99
                        conf[t] = 0.9 if op < tracked else 0.003
                f[f"confidences/{n}"] = conf
        f.attrs.update(task=task.name, llm_type="reset", llm_description="Pick up the cup.", which_llm_description="1")
    k = K if K is not None else np.array([[73.66339, 0, 96.0], [0, 73.66339, 54.0], [0, 0, 1]])
    writer = cv2.VideoWriter(str(task / f"{index}.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30.0, (W, H))
    for t in range(frames if video_frames is None else video_frames):
        image = np.full((H, W, 3), 40, np.uint8)
        for side in ("left", "right"):
            p = cam_pos[f"{side}Hand"][min(t, frames - 1)]
            u, v = k[0, 0] * p[0] / p[2] + k[0, 2], k[1, 1] * p[1] / p[2] + k[1, 2]
            cv2.circle(image, (int(round(u * 16)), int(round(v * 16))), 4 * 16, (255, 255, 255), -1, cv2.LINE_AA, 4)
        writer.write(image)
    writer.release()
    return {n: np.array(v) for n, v in cam_pos.items()}


def decode(root: Path, data: Path, *extra: str):
    return run_cli(
        "run",
        "stage=decode",
        "dataset=egodex",
        f"paths.datasets.egodex={data}",
        f"paths.root={root}",
        "ray.num_cpus=2",
        f"dataset.segment.num_frames={T}",
        "dataset.preprocess.height=54",
        *extra,
    )


def blob_centroid(frame: np.ndarray, uv: np.ndarray, radius: int = 4) -> np.ndarray:
    gray = frame.astype(np.float64).mean(-1) - 45.0
    u0, v0 = int(round(uv[0])), int(round(uv[1]))
    window = np.clip(gray[v0 - radius : v0 + radius + 1, u0 - radius : u0 + radius + 1], 0, None)
    assert window.sum() > 300, f"no marker near {uv}"
    vv, uu = np.mgrid[v0 - radius : v0 + radius + 1, u0 - radius : u0 + radius + 1]
    return np.array([(uu * window).sum(), (vv * window).sum()]) / window.sum()


def test_mapping_table_names_the_openpose_joints():
    assert len(OPENPOSE_JOINTS) == 21 and len(set(OPENPOSE_JOINTS)) == 21
    # Spot checks by anatomy: wrist, thumb tip, index MCP (ARKit "Knuckle"), middle DIP, pinky tip.
    assert OPENPOSE_JOINTS[0] == "Hand" and OPENPOSE_JOINTS[4] == "ThumbTip"
    assert OPENPOSE_JOINTS[5] == "IndexFingerKnuckle" and OPENPOSE_JOINTS[11] == "MiddleFingerIntermediateTip"
    assert OPENPOSE_JOINTS[17] == "LittleFingerKnuckle" and OPENPOSE_JOINTS[20] == "LittleFingerTip"
    assert not any("Metacarpal" in n for n in OPENPOSE_JOINTS)  # palm-internal joints have no OpenPose slot
    assert all(f"right{n}" in NAMES for n in OPENPOSE_JOINTS)


def test_confident_frames_needs_the_wrist_and_enough_joints():
    conf = np.full((4, 21), 0.9)
    conf[1, 0] = 0.01  # untracked wrist
    conf[2, 5:] = 0.01  # 5 of 21 tracked
    conf[3, 12:] = 0.01  # 12 of 21 tracked
    assert confident_frames(conf, 0.1, 11).tolist() == [True, False, False, True]


def test_decode_projects_joints_onto_the_markers(tmp_path):
    data = tmp_path / "egodex"
    K = np.array([[150.0, 0, 90], [0, 150.0, 50], [0, 0, 1]])
    # Right hand: frame 2 untracked, frame 3 only 5 joints tracked (both dropped), frame 4 with 12 (kept).
    truth = {
        "test/basic_pick_place/0": write_episode(
            data / "test" / "basic_pick_place", 0, 2 * T + 1, 1, K, low_conf={2: 0, 3: 5, 4: 12}
        ),
        "part1/stack_cups/0": write_episode(data / "part1" / "stack_cups", 0, 2 * T + 1, 2, None),
    }
    root = tmp_path / "run"
    result = decode(root, data)
    assert result.returncode == 0, result.stderr
    assert "empty camera/intrinsic; using EgoDex's documented constant K" in result.stdout + result.stderr
    store = SegmentStore(root / "segments")
    cams = {c["segment_id"]: c for c in store.cameras().to_pylist()}
    assert sorted(cams) == [f"egodex/{s}/{st:06d}" for s in sorted(truth) for st in (0, T)]
    assert {c["split"] for c in cams.values()} == {"train"}
    explicit, constant = cams["egodex/test/basic_pick_place/0/000000"], cams["egodex/part1/stack_cups/0/000000"]
    assert (explicit["width"], explicit["height"]) == (96, 54)
    assert [explicit[k] for k in ("fx", "fy", "cx", "cy")] == pytest.approx([75.0, 75.0, 45.0, 25.0])
    assert [constant[k] for k in ("fx", "fy", "cx", "cy")] == pytest.approx([36.831695, 36.831695, 48.0, 27.0])

    hands, index = store.hands(), store.index()
    assert hands.column("vertices").null_count == hands.num_rows  # joints only
    # Camera poses: one per segment frame (also where a hand is dropped); applied to the camera-frame
    # ground truth they give back the file's own world-frame joint positions.
    poses = store.camera_poses(store.cameras())
    assert poses.num_rows == 2 * 2 * T
    pose_row = {k: i for i, k in enumerate(zip(*(poses.column(c).to_pylist() for c in ("segment_id", "frame"))))}
    R_pose, t_pose = tables.camera_pose_arrays(poses)
    seen = set()
    for row in range(hands.num_rows):
        sid, f, side = (hands.column(k)[row].as_py() for k in ("segment_id", "frame", "side"))
        sequence, start = sid[len("egodex/") :].rsplit("/", 1)
        t = int(start) + f
        seen.add((sequence, t, side))
        joints = tables.hand_array(hands.slice(row, 1), "joints3d")[0]
        want = np.stack([truth[sequence][f"{side}{n}"][t] for n in OPENPOSE_JOINTS])
        assert np.allclose(joints, want, atol=1e-4), (sid, f, side)  # independent world→camera (float32 file)
        with h5py.File(data / f"{sequence}.hdf5", "r") as h5:
            world = np.stack([h5[f"transforms/{side}{n}"][t, :3, 3] for n in OPENPOSE_JOINTS])
        i = pose_row[(sid, f)]
        assert np.allclose(joints @ R_pose[i].T + t_pose[i], world, atol=1e-4), (sid, f, side)
        k = cams[sid]
        uv = np.array(
            [k["fx"] * joints[0, 0] / joints[0, 2] + k["cx"], k["fy"] * joints[0, 1] / joints[0, 2] + k["cy"]]
        )
        grid, r = index[sid]
        assert np.linalg.norm(blob_centroid(store.read_segment(grid, r)[f], uv) - uv) < 1.0, (sid, f, side)
    expected = {(s, t, side) for s in truth for t in range(2 * T) for side in ("left", "right")}
    expected -= {("test/basic_pick_place/0", 2, "right"), ("test/basic_pick_place/0", 3, "right")}
    assert seen == expected


def test_bad_episodes_fail_by_file_and_the_rest_decodes(tmp_path):
    task = tmp_path / "egodex" / "part2" / "pour"
    K = np.array([[150.0, 0, 90], [0, 150.0, 50], [0, 0, 1]])
    write_episode(task, 0, T, 1, K)  # good
    write_episode(task, 1, T, 2, K)
    (task / "1.mp4").unlink()  # labels without video
    write_episode(task, 2, T, 3, K)
    (task / "2.hdf5").write_bytes(os.urandom(2048))  # corrupt labels
    write_episode(task, 3, T + 2, 4, K, video_frames=T + 3)  # 8 video frames, 7 label frames
    write_episode(task, 4, T - 2, 5, K)  # shorter than one segment
    write_episode(task, 5, 2 * T, 6, K)
    blob = (task / "5.mp4").read_bytes()
    (task / "5.mp4").write_bytes(blob[: len(blob) // 2])  # truncated video
    write_episode(task, 6, T, 7, K, drop="leftRingFingerTip")  # a joint dataset missing
    root = tmp_path / "run"
    result = decode(root, tmp_path / "egodex")
    assert result.returncode == 1, result.stdout + result.stderr
    failures = {f["item"].split(":")[0].rsplit("/", 1)[1]: f["error"] for f in art.read_failures(root / "segments")}
    expect = {
        "1": "pour/1.mp4: missing (its labels 1.hdf5 are there)",
        "2": "pour/2.hdf5: not a readable HDF5 file",
        "3": "pour/3.mp4: 8 video frame(s) but",
        "4": f"pour/4.mp4: has 3 frame(s), fewer than one segment of {T}",
        "5": "pour/5.mp4: cannot be opened as a video",
        "6": "pour/6.hdf5: no transforms/leftRingFingerTip",
    }
    assert set(failures) == set(expect), failures
    for item, text in expect.items():
        assert text in failures[item], (item, failures[item])
        assert f"pour/{item}" in result.stderr
    good = SegmentStore(root / "segments").read_item_tables("egodex%2Fpart2%2Fpour%2F0:000000")
    assert [c["segment_id"] for c in good[0].to_pylist()] == ["egodex/part2/pour/0/000000"]
    assert good[1].num_rows == 2 * T


def test_missing_root_and_parts_are_clear_errors(tmp_path):
    with pytest.raises(SourceError, match="EgoDex root not found"):
        EgoDexSource(tmp_path / "nope").sequences()
    (tmp_path / "egodex").mkdir()
    with pytest.raises(SourceError, match="no such EgoDex part folder"):
        EgoDexSource(tmp_path / "egodex", parts=["part1"]).sequences()


def test_check_script_draws_the_skeletons(tmp_path, capsys):
    from vidihand.sources.egodex_check import main

    K = np.array([[150.0, 0, 90], [0, 150.0, 50], [0, 0, 1]])
    write_episode(tmp_path / "egodex" / "test" / "pour", 0, 4, 1, K)
    write_episode(tmp_path / "egodex" / "test" / "stack", 0, 4, 2, K)
    out = tmp_path / "check.png"
    assert main([str(tmp_path / "egodex"), str(out), "--task", "stack", "--frames", "0,2"]) == 0
    assert cv2.imread(str(out)).shape == (H, 2 * W, 3)
    printed = capsys.readouterr().out
    assert "test/stack/0: 4 frames 192x108" in printed and "pour" not in printed
    # Frame 2's left wrist: camera (-0.08, 0.0, 0.4) → pixel (90 − 150·0.2, 50).
    assert "frame 2 left  wrist camera [-0.08, 0.0, 0.4] m -> pixel (60.0, 50.0)" in printed


def test_camera_poses_after_the_hands_reuse_the_episode_read_and_equal_a_fresh_read(tmp_path, monkeypatch):
    """Decode reads an episode's hands, then its camera poses: the second call must not fetch the file
    again (on an object store that is a second whole-episode download) and must give what a fresh read gives."""
    import vidihand.sources.egodex as egodex

    write_episode(tmp_path / "egodex" / "part1" / "stack_cups", 0, 2 * T + 1, 2, None)
    write_episode(tmp_path / "egodex" / "part1" / "stack_cups", 1, 2 * T + 1, 3, None)
    first, second = EgoDexSource(str(tmp_path / "egodex")).sequences()
    fresh = EgoDexSource(str(tmp_path / "egodex")).read_camera_poses(first)
    source = EgoDexSource(str(tmp_path / "egodex"))
    source.read_hands(first)
    opened = []
    real = egodex.fetched
    monkeypatch.setattr(egodex, "fetched", lambda where: opened.append(str(where)) or real(where))
    assert np.array_equal(source.read_camera_poses(first), fresh) and opened == []
    assert source.read_camera_poses(second).shape == (2 * T + 1, 4, 4) and len(opened) == 1  # another episode: read
    with h5py.File(tmp_path / "egodex" / "part1" / "stack_cups" / "0.hdf5", "r") as f:
        assert np.allclose(fresh[:, :3, 3], f["transforms/camera"][:, :3, 3])  # the camera's position is kept
