"""HOT3D-Clips source: tar fixtures in the real layout, decoded through the real CLI.

The fixture clips are FISHEYE624 images with a white disc drawn at the fisheye projection of each
hand's wrist, plus the real member layout (cameras.json, hands.json with PCA thetas and the smplx
world wrist transform, __hand_shapes.json__). After decode (undistort, turn upright, resize), the
ground-truth wrist projected with the cameras-table intrinsics must land on its disc.
"""

from __future__ import annotations

import functools
import io
import json
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers import run_cli
from scipy.spatial.transform import Rotation

from cache_schema import artifact as art
from cache_schema import tables
from cache_schema.segments import SegmentStore
from vidihand.hands.mano import load_hand_models, load_mano_pickle
from vidihand.hands.posing import pca_to_hand_pose
from vidihand.hands.synthetic import write_synthetic_mano
from vidihand.sources.base import SourceError, seeded_test_split
from vidihand.sources.hot3d import Hot3dClipsSource
from vidihand.sources.lenses import Fisheye624

T = 5  # frames per segment in these tests
SIZE = 128  # fisheye image side (Aria RGB is 1408)
UPRIGHT = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # x' = -y, y' = x for a 90° clockwise turn
CALIB = {
    "label": "camera-rgb",
    "stream_id": "214-1",
    "serial_number": "test",
    "image_width": SIZE,
    "image_height": SIZE,
    "projection_model_type": "CameraModelType.FISHEYE624",
    "projection_params": [42.0, 64.4, 63.2, 0.03, -0.01, 0.002, 0.0, 0.0, 0.0, 2e-4, -1e-4, 1e-4, 0.0, -1e-4, 0.0],
    "T_device_from_camera": {"translation_xyz": [0, 0, 0], "quaternion_wxyz": [1, 0, 0, 0]},
    "max_solid_angle": 1.4,
}


def pose_json(R: np.ndarray, t: np.ndarray) -> dict:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return {"quaternion_wxyz": [w, x, y, z], "translation_xyz": [float(v) for v in t]}


def make_scene(seed: int, frames: int, mano: Path) -> dict:
    """World-frame MANO params whose wrists sit at known camera-frame points, per frame."""
    rng = np.random.default_rng(seed)
    models = mano_files(mano)[0]
    betas = rng.normal(scale=0.5, size=10)
    scene = {"betas": betas, "frames": []}
    for t in range(frames):
        R_wc = Rotation.from_rotvec(rng.normal(scale=0.3, size=3)).as_matrix()
        t_wc = rng.normal(scale=0.5, size=3)
        hands = {}
        for side, sign in (("left", -1.0), ("right", 1.0)):
            wrist_cam = np.array([sign * 0.12, -0.04 + 0.01 * t, 0.3])
            model = models[side]
            v = model.v_template.numpy() + np.einsum("vcs,s->vc", model.shapedirs.numpy(), betas)
            j0 = model.j_regressor.numpy()[0] @ v
            transl = R_wc @ wrist_cam + t_wc - j0  # smplx: world wrist = J0 + transl
            hands[side] = {
                "thetas": rng.normal(scale=0.6, size=15),
                "orient": rng.normal(scale=0.8, size=3),
                "transl": transl,
                "wrist_cam": wrist_cam,
            }
        scene["frames"].append({"R_wc": R_wc, "t_wc": t_wc, "hands": hands})
    return scene


def write_clip(path: Path, scene: dict, omit: set = frozenset(), replace: dict | None = None) -> Path:
    """A HOT3D-Clips tar: <frame>.{image_214-1.jpg,cameras.json,hands.json,info.json} + __hand_shapes.json__."""
    fisheye = Fisheye624.from_calibration(CALIB, "fixture")
    members = {}
    for t, frame in enumerate(scene["frames"]):
        key = f"{t:06d}"
        image = np.full((SIZE, SIZE, 3), 40, np.uint8)
        for side, hand in frame["hands"].items():
            u, v = fisheye.project(hand["wrist_cam"])
            cv2.circle(image, (int(round(u * 16)), int(round(v * 16))), 4 * 16, (255, 255, 255), -1, cv2.LINE_AA, 4)
        members[f"{key}.image_214-1.jpg"] = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 98])[1].tobytes()
        cams = {"214-1": {"calibration": CALIB, "T_world_from_camera": pose_json(frame["R_wc"], frame["t_wc"])}}
        members[f"{key}.cameras.json"] = json.dumps(cams).encode()
        hands = {
            side: {
                "mano_pose": {"thetas": h["thetas"].tolist(), "wrist_xform": [*h["orient"], *h["transl"]]},
                "umetrack_pose": {"joint_angles": [0.0] * 20, "T_world_from_wrist": pose_json(np.eye(3), h["transl"])},
            }
            for side, h in frame["hands"].items()
        }
        members[f"{key}.hands.json"] = json.dumps(hands).encode()
        members[f"{key}.info.json"] = json.dumps({"device": "Aria", "sequence_id": "P0001_test"}).encode()
    members["__hand_shapes.json__"] = json.dumps({"mano": scene["betas"].tolist(), "umetrack": {}}).encode()
    members.update(replace or {})
    path.parent.mkdir(parents=True, exist_ok=True)
    with tarfile.open(path, "w") as tar:
        for name in sorted(members):
            if name in omit:
                continue
            info = tarfile.TarInfo(name)
            info.size = len(members[name])
            tar.addfile(info, io.BytesIO(members[name]))
    return path


def decode(root: Path, data: Path, mano: Path, *extra: str):
    return run_cli(
        "run",
        "stage=decode",
        "dataset=hot3d",
        f"paths.datasets.hot3d={data}",
        f"paths.root={root}",
        "hand_model=mano",
        f"hand_model.path={mano}",
        "ray.num_cpus=2",
        f"dataset.segment.num_frames={T}",
        "dataset.preprocess.height=64",
        *extra,
    )


@pytest.fixture(scope="module")
def mano(tmp_path_factory) -> Path:
    return write_synthetic_mano(tmp_path_factory.mktemp("mano"))


@functools.lru_cache(maxsize=4)
def mano_files(mano: Path):
    return load_hand_models(mano), {s: load_mano_pickle(mano / f"MANO_{s.upper()}.pkl") for s in ("left", "right")}


def expected_camera_hand(scene: dict, t: int, side: str, mano: Path):
    """Independent world→camera: pose the hand in the world (smplx semantics), move it rigidly.
    Returns the camera-frame joints, orientation and pose, and the world-frame joints."""
    model, data = mano_files(mano)[0][side], mano_files(mano)[1][side]
    frame, hand = scene["frames"][t], scene["frames"][t]["hands"][side]
    aa = hand["thetas"] @ data["hands_components"][:15] + data["hands_mean"]
    pose = Rotation.from_rotvec(aa.reshape(15, 3)).as_matrix()
    R_w = Rotation.from_rotvec(hand["orient"]).as_matrix()
    with torch.no_grad():
        out = model(torch.from_numpy(R_w[None]), torch.from_numpy(pose[None]), torch.from_numpy(scene["betas"][None]))
    v = model.v_template.numpy() + np.einsum("vcs,s->vc", model.shapedirs.numpy(), scene["betas"])
    wrist_w = model.j_regressor.numpy()[0] @ v + hand["transl"]
    joints_w = out.joints[0].numpy() + wrist_w
    cam_from_world = np.linalg.inv(
        np.block([[frame["R_wc"], frame["t_wc"][:, None]], [np.zeros((1, 3)), np.ones((1, 1))]])
    )
    joints_cam = joints_w @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    return joints_cam @ UPRIGHT.T, UPRIGHT @ cam_from_world[:3, :3] @ R_w, pose, joints_w


def blob_centroid(frame: np.ndarray, uv: np.ndarray, radius: int = 4) -> np.ndarray:
    gray = frame.astype(np.float64).mean(-1) - 40.0
    u0, v0 = int(round(uv[0])), int(round(uv[1]))
    window = np.clip(gray[v0 - radius : v0 + radius + 1, u0 - radius : u0 + radius + 1], 0, None)
    assert window.sum() > 300, f"no marker near {uv}"
    vv, uu = np.mgrid[v0 - radius : v0 + radius + 1, u0 - radius : u0 + radius + 1]
    return np.array([(uu * window).sum(), (vv * window).sum()]) / window.sum()


def test_fisheye624_matches_hand_computed_values():
    # Pure arctan projection: a ray at angle θ from +z lands f·θ from the principal point.
    plain = Fisheye624(100, 100, 40.0, 40.0, 50.0, 49.0, (0.0,) * 12)
    theta = 0.7
    uv = plain.project(np.array([np.sin(theta), 0.0, np.cos(theta)]))
    assert uv == pytest.approx([50.0 + 40.0 * theta, 49.0], abs=1e-9)
    # One radial, one tangential and one thin-prism term, worked out by hand for the ray above.
    model = Fisheye624(100, 100, 40.0, 40.0, 50.0, 49.0, (0.1, 0, 0, 0, 0, 0, 0.01, 0.02, 0.003, 0, 0.004, 0))
    u = theta * (1 + 0.1 * theta**2)  # radial, v stays 0
    r2 = u * u
    du = 0.01 * (r2 + 2 * u * u) + 0.003 * r2  # p1 (r²+2u²) + s1 r²
    dv = 2 * 0.01 * 0.0 + 0.02 * r2 + 0.004 * r2  # p2 (r²+2v²) + s3 r²
    assert model.project(np.array([np.sin(theta), 0.0, np.cos(theta)])) == pytest.approx(
        [50.0 + 40.0 * (u + du), 49.0 + 40.0 * dv], abs=1e-9
    )


def test_pca_to_hand_pose_adds_the_mean(mano):
    data = load_mano_pickle(mano / "MANO_RIGHT.pkl")
    thetas = np.random.default_rng(0).normal(size=(2, 15))
    got = pca_to_hand_pose(thetas, data["hands_components"], data["hands_mean"])
    want = Rotation.from_rotvec(
        (thetas @ data["hands_components"][:15] + data["hands_mean"]).reshape(-1, 3)
    ).as_matrix()
    assert np.allclose(got, want.reshape(2, 15, 3, 3), atol=1e-10)
    assert not np.allclose(got, pca_to_hand_pose(thetas, data["hands_components"], 0 * data["hands_mean"]))


def test_decode_projects_ground_truth_onto_the_markers_and_splits(mano, tmp_path):
    data = tmp_path / "hot3d"
    scenes = {i: make_scene(i, 2 * T + 1, mano) for i in range(1, 5)}  # 11 frames: 2 segments + tail
    for i, scene in scenes.items():
        write_clip(data / "train_aria" / f"clip-{i:06d}.tar", scene)
    root = tmp_path / "run"
    result = decode(
        root,
        data,
        mano,
        "dataset.kwargs.test_fraction=0.5",
        "dataset.kwargs.split_seed=3",
        "dataset.kwargs.split_by=clip",
    )
    assert result.returncode == 0, result.stderr
    store = SegmentStore(root / "segments")
    cams = {c["segment_id"]: c for c in store.cameras().to_pylist()}
    assert sorted(cams) == [f"hot3d/train_aria/clip-{i:06d}/{s:06d}" for i in range(1, 5) for s in (0, T)]
    # Pinhole: fisheye f, centred principal point, 128 → 64 (scale 0.5), upright keeps a square.
    cam = cams["hot3d/train_aria/clip-000001/000000"]
    assert (cam["width"], cam["height"], cam["fps"]) == (64, 64, 30.0)
    assert [cam["fx"], cam["fy"], cam["cx"], cam["cy"]] == pytest.approx([21.0, 21.0, 31.75, 31.75])
    # Split: round(0.5·4) = 2 clips, by a seed-3 permutation of the sorted names; recorded in the artifact.
    names = [f"train_aria/clip-{i:06d}" for i in range(1, 5)]
    test = {names[j] for j in np.random.default_rng(3).permutation(4)[:2]}
    assert {c["sequence"] for c in cams.values() if c["split"] == "test"} == test
    assert seeded_test_split(names, 0.5, 3) == test
    recorded = {s[0]: s[1] for s in art.read_meta(root / "segments").provenance_inputs["parts"]["hot3d"]["sequences"]}
    assert recorded == {n: ("test" if n in test else "train") for n in names}

    hands, index = store.hands(), store.index()
    # Camera poses: one per segment frame, and applied to the camera-frame ground truth they give
    # back the world-frame joints of the clip's own MANO fit (posed independently above).
    poses = store.camera_poses(store.cameras())
    assert poses.num_rows == 4 * 2 * T
    pose_row = {k: i for i, k in enumerate(zip(*(poses.column(c).to_pylist() for c in ("segment_id", "frame"))))}
    R_pose, t_pose = tables.camera_pose_arrays(poses)
    checked = 0
    for row in range(hands.num_rows):
        sid, f, side = (hands.column(k)[row].as_py() for k in ("segment_id", "frame", "side"))
        clip = int(sid.split("clip-")[1].split("/")[0])
        t = int(sid.rsplit("/", 1)[1]) + f  # frame alignment: segment start + frame within it
        joints = tables.hand_array(hands.slice(row, 1), "joints3d")[0]
        want_joints, want_orient, want_pose, want_world = expected_camera_hand(scenes[clip], t, side, mano)
        assert np.allclose(joints, want_joints, atol=1e-5)
        i = pose_row[(sid, f)]
        assert np.allclose(joints @ R_pose[i].T + t_pose[i], want_world, atol=1e-5)
        assert np.allclose(tables.hand_array(hands.slice(row, 1), "global_orient")[0], want_orient, atol=1e-5)
        assert np.allclose(tables.hand_array(hands.slice(row, 1), "hand_pose")[0], want_pose, atol=1e-5)
        assert np.allclose(tables.hand_array(hands.slice(row, 1), "betas")[0], scenes[clip]["betas"], atol=1e-6)
        k = cams[sid]
        uv = np.array(
            [k["fx"] * joints[0, 0] / joints[0, 2] + k["cx"], k["fy"] * joints[0, 1] / joints[0, 2] + k["cy"]]
        )
        grid, r = index[sid]
        image = store.read_segment(grid, r)[f]
        assert np.linalg.norm(blob_centroid(image, uv) - uv) < 1.0, (sid, f, side)
        checked += 1
    assert checked == 4 * 2 * T * 2  # 4 clips x 2 segments x T frames x 2 hands; the tail frame is dropped


def test_test_split_is_by_recording_by_default_and_names_where_it_looked(mano, tmp_path, caplog):
    """tex:203, tex:893: 5% of the sequences. Clips 1-2 are one recording (clip_definitions.json), clip 3
    another (its info.json), clip 4 names none (split on its own, with a warning saying where we looked)."""
    data = tmp_path / "hot3d"
    for i in range(1, 5):
        info = {"device": "Aria"} | ({"sequence_id": "P0003_b"} if i == 3 else {})
        write_clip(
            data / "train_aria" / f"clip-{i:06d}.tar",
            make_scene(i, T, mano),
            replace={f"{t:06d}.info.json": json.dumps(info).encode() for t in range(T)},
        )
    (data / "clip_definitions.json").write_text(
        json.dumps({"1": {"sequence_id": "P0001_a"}, "2": {"sequence_id": "P0001_a"}})
    )
    with caplog.at_level("WARNING", logger="vidihand.sources.hot3d"):
        infos = Hot3dClipsSource(str(data), str(mano), test_fraction=0.5, split_seed=1).sequences()
    split = {i.sequence: i.split for i in infos}
    assert split["train_aria/clip-000001"] == split["train_aria/clip-000002"]  # one recording, one side
    groups = ["P0001_a", "P0001_a", "P0003_b", "train_aria/clip-000004"]
    test = seeded_test_split(groups, 0.5, 1)  # round(0.5 x 3 recordings) = 2 of them
    assert len(test) == 2
    assert split == {f"train_aria/clip-{i:06d}": ("test" if groups[i - 1] in test else "train") for i in range(1, 5)}
    (warning,) = [r.getMessage() for r in caplog.records if "no recording id" in r.getMessage()]
    assert "clip-000004.tar" in warning and "clip_definitions.json" in warning and "000000.info.json" in warning
    by_clip = Hot3dClipsSource(str(data), str(mano), test_fraction=0.5, split_seed=1, split_by="clip").sequences()
    assert sum(i.split == "test" for i in by_clip) == 2  # round(0.5 x 4 clips)


def test_bad_clips_fail_by_file_and_the_rest_decodes(mano, tmp_path):
    data = tmp_path / "hot3d" / "train_aria"
    scene = make_scene(7, T + 2, mano)
    write_clip(data / "clip-000010.tar", scene)  # good
    full = write_clip(tmp_path / "full.tar", scene).read_bytes()
    (data / "clip-000011.tar").write_bytes(full[: len(full) * 3 // 5])  # truncated download
    write_clip(data / "clip-000012.tar", scene, replace={"000002.image_214-1.jpg": b"\xff\xd8garbage" * 50})
    write_clip(data / "clip-000013.tar", scene, replace={"000001.hands.json": b"{not json"})
    write_clip(data / "clip-000014.tar", scene, omit={f"{t:06d}.hands.json" for t in (5, 6)})  # labels short
    write_clip(data / "clip-000015.tar", make_scene(8, T - 2, mano))  # shorter than one segment
    write_clip(data / "clip-000016.tar", scene, omit={"__hand_shapes.json__"})  # missing betas
    root = tmp_path / "run"
    result = decode(root, tmp_path / "hot3d", mano)
    assert result.returncode == 1, result.stdout + result.stderr
    failures = {f["item"].split(":")[0]: f["error"] for f in art.read_failures(root / "segments")}
    expect = {
        "clip-000011": "clip-000011.tar: not a readable tar (unexpected end of data)",
        "clip-000012": "clip-000012.tar: member 000002.image_214-1.jpg is not a decodable JPEG",
        "clip-000013": "clip-000013.tar: member 000001.hands.json is not valid JSON",
        "clip-000014": "clip-000014.tar: 7 frame image(s) but 5 *.hands.json member(s)",
        "clip-000015": f"clip-000015.tar: has 3 frame(s), fewer than one segment of {T}",
        "clip-000016": "clip-000016.tar: has hands.json but no __hand_shapes.json__",
    }
    assert {k.rsplit("/", 1)[1] for k in failures} == set(expect), failures
    for item, error in failures.items():
        assert expect[item.rsplit("/", 1)[1]] in error, (item, error)
    good = SegmentStore(root / "segments").read_item_tables("hot3d%2Ftrain_aria%2Fclip-000010:000000")
    assert [c["segment_id"] for c in good[0].to_pylist()] == ["hot3d/train_aria/clip-000010/000000"]
    assert good[1].num_rows == 2 * T


def test_missing_root_and_subset_are_clear_errors(mano, tmp_path):
    with pytest.raises(SourceError, match="HOT3D-Clips root not found"):
        Hot3dClipsSource(tmp_path / "nope", mano).sequences()
    (tmp_path / "hot3d").mkdir()
    with pytest.raises(SourceError, match="train_aria: no such subset folder"):
        Hot3dClipsSource(tmp_path / "hot3d", mano).sequences()


def test_check_script_draws_the_skeletons(mano, tmp_path, capsys):
    from vidihand.sources.hot3d_check import main

    scene = make_scene(3, 4, mano)
    write_clip(tmp_path / "hot3d" / "train_aria" / "clip-000003.tar", scene)
    write_clip(tmp_path / "hot3d" / "train_aria" / "clip-000004.tar", make_scene(4, 4, mano))
    out = tmp_path / "check.png"
    assert (
        main([str(tmp_path / "hot3d"), str(out), "--mano", str(mano), "--clip", "clip-000003", "--frames", "1,3"]) == 0
    )
    image = cv2.imread(str(out))
    assert image.shape == (SIZE, 2 * SIZE, 3)  # two upright pinhole frames side by side
    printed = capsys.readouterr().out
    assert "train_aria/clip-000003: 4 frames 128x128" in printed and "clip-000004" not in printed
    # Frame 3's right wrist: camera (0.12, -0.01, 0.3) → upright (0.01, 0.12, 0.3)
    # → pixel (63.5 + 42·0.01/0.3, 63.5 + 42·0.4).
    assert "frame 3 right wrist camera [0.01, 0.12, 0.3] m -> pixel (64.9, 80.3)" in printed
