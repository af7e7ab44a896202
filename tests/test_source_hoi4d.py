"""HOI4D source: a fixture in HOI4D's release layout (HOI4D_release/<seq>/align_rgb/image.mp4,
handpose/refinehandpose_{right,left}/<seq>/<t>.pickle, camera_params/<camera>/intrin.npy),
decoded through the real CLI.

The fixture designs each hand's camera-frame wrist track, derives the manopth `trans` HOI4D would
store (trans = wrist − J0(β)), and paints a blob at the wrist's projection into every video frame;
after decode (resize 320x180 → 214x120, padded to 224x128) the blobs must sit where the
ground-truth joints project with the cameras table's intrinsics.
"""

from __future__ import annotations

import pickle
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers import run_cli

from cache_schema import artifact as art
from cache_schema.segments import SegmentStore
from vidihand.hands.geometry import axis_angle_to_matrix
from vidihand.hands.mano import load_hand_models, load_mano_pickle
from vidihand.hands.synthetic import write_synthetic_mano

W, H = 320, 180  # raw frames (HOI4D's 1920x1080 aspect)
OUT_W, OUT_H = 214, 120  # 320·120/180 = 213.3 → nearest even width 214 (as 1920x1080 → 854x480)
T = 5
K = {
    "ZY20210800001": np.array([[300.0, 0, 161.5], [0, 299.0, 89.0], [0, 0, 1]]),
    "ZY20210800002": np.array([[280.0, 0, 158.0], [0, 281.0, 92.5], [0, 0, 1]]),
}
GOOD = {
    "ZY20210800001/H1/C1/N01/S1/s01/T1": {"right": range(12), "left": range(3, 9)},
    "ZY20210800002/H2/C5/N10/S20/s02/T2": {"right": [*range(0, 5), *range(7, 12)], "left": []},
}


def j0_raw(raw: dict, betas: np.ndarray) -> np.ndarray:
    v = raw["v_template"][None] + np.einsum("nk,vck->nvc", betas, raw["shapedirs"])
    return np.einsum("v,nvc->nc", raw["J_regressor"][0], v)


def wrist_track(side: str, n: int) -> np.ndarray:
    """Camera-frame wrist per frame: ~7 raw px of motion per frame."""
    t = np.arange(n) - n / 2
    x0, y0 = (0.06, 0.03) if side == "right" else (-0.08, -0.04)
    return np.stack([x0 + 0.012 * t, y0 + 0.002 * t, 0.5 + 0.003 * t], 1)


def write_sequence(
    root: Path,
    raw: dict,
    name: str,
    frames: int,
    labels: dict,
    seed: int,
    video: bool = True,
    extra_label: int | None = None,
    models: dict | None = None,
) -> dict:
    """Write one sequence; return {side: {t: (poseCoeff, beta, wrist)}} as stored."""
    rng = np.random.default_rng(seed)
    camera = name.split("/")[0]
    (root / "camera_params" / camera).mkdir(parents=True, exist_ok=True)
    np.save(root / "camera_params" / camera / "intrin.npy", K[camera])
    stored = {}
    for side, ts in labels.items():
        ts = list(ts) + ([extra_label] if extra_label is not None and side == "right" else [])
        folder = root / "handpose" / f"refinehandpose_{side}" / name
        folder.mkdir(parents=True, exist_ok=True)
        beta = rng.normal(scale=1.0, size=10).astype(np.float32)
        track = wrist_track(side, max(frames, max(ts, default=0) + 1))
        stored[side] = {}
        for t in ts:
            pose = np.concatenate([rng.normal(scale=0.8, size=3), rng.normal(scale=0.25, size=45)]).astype(np.float32)
            trans = (track[t] - j0_raw(raw[side], beta[None].astype(np.float64))[0]).astype(np.float32)
            kps2d = np.zeros((21, 2), np.float32)
            if models is not None:  # the 2D keypoints HOI4D stores: the fitted hand's joints, projected
                p64 = pose.astype(np.float64)
                with torch.no_grad():
                    j = (
                        models[side](
                            torch.from_numpy(axis_angle_to_matrix(p64[None, :3])),
                            torch.from_numpy(axis_angle_to_matrix(p64[3:].reshape(1, 15, 3))),
                            torch.from_numpy(beta[None].astype(np.float64)),
                        )
                        .joints[0]
                        .numpy()
                        + track[t]
                    )
                kps2d = (j[:, :2] / j[:, 2:] * K[camera][[0, 1], [0, 1]] + K[camera][:2, 2]).astype(np.float32)
            with open(folder / f"{t}.pickle", "wb") as f:
                pickle.dump({"poseCoeff": pose, "beta": beta, "trans": trans, "kps2D": kps2d}, f, protocol=2)
            stored[side][t] = (pose, beta, track[t])
    if video:
        path = root / "HOI4D_release" / name / "align_rgb" / "image.mp4"
        path.parent.mkdir(parents=True, exist_ok=True)
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 15.0, (W, H))
        y, x = np.mgrid[0:H, 0:W].astype(np.float64)
        for t in range(frames):
            img = np.zeros((H, W))
            for side, by_t in stored.items():
                if t in by_t:
                    c = by_t[t][2]
                    u, v = (
                        K[camera][0, 0] * c[0] / c[2] + K[camera][0, 2],
                        K[camera][1, 1] * c[1] / c[2] + K[camera][1, 2],
                    )
                    img += 250.0 * np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * 2.5**2))
            writer.write(np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2))
        writer.release()
    return stored


@pytest.fixture(scope="module")
def decoded(tmp_path_factory):
    base = tmp_path_factory.mktemp("hoi4d")
    mano_dir = write_synthetic_mano(base / "mano", seed=4)
    left = load_mano_pickle(mano_dir / "MANO_LEFT.pkl")  # give the left file the official sign bug
    left["shapedirs"] = left["shapedirs"].copy()
    left["shapedirs"][:, 0, :] *= -1
    (mano_dir / "MANO_LEFT.pkl").write_bytes(pickle.dumps(left, protocol=2))
    raw = {s: load_mano_pickle(mano_dir / f"MANO_{s.upper()}.pkl") for s in ("left", "right")}
    data = base / "hoi4d"
    models = load_hand_models(mano_dir)
    stored = {
        name: write_sequence(data, raw, name, 12, labels, seed=i, models=models)
        for i, (name, labels) in enumerate(GOOD.items())
    }
    seq = "ZY20210800001/H1/C1/N{:02d}/S1/s01/T1".format
    write_sequence(data, raw, seq(2), 12, {"right": range(12)}, seed=10, video=False)  # missing video
    write_sequence(data, raw, seq(3), 12, {"right": range(12)}, seed=11)  # truncated video
    mp4 = data / "HOI4D_release" / seq(3) / "align_rgb" / "image.mp4"
    mp4.write_bytes(mp4.read_bytes()[:1500])
    write_sequence(data, raw, seq(4), 12, {"right": range(12)}, seed=12)  # corrupt pickle
    bad = data / "handpose" / "refinehandpose_right" / seq(4) / "6.pickle"
    bad.write_bytes(bad.read_bytes()[:60] + b"\x00garbage" * 8)
    write_sequence(data, raw, seq(5), 12, {"right": range(12)}, seed=13)  # the known (1,) poseCoeff defect
    p = data / "handpose" / "refinehandpose_right" / seq(5) / "2.pickle"
    p.write_bytes(
        pickle.dumps(
            {
                "poseCoeff": np.zeros(1, np.float32),
                "beta": np.zeros(10, np.float32),
                "trans": np.zeros(3, np.float32),
                "kps2D": np.zeros((21, 2), np.float32),
            },
            protocol=2,
        )
    )
    write_sequence(data, raw, seq(6), 12, {"right": range(12)}, seed=14, extra_label=15)  # labels beyond the video
    write_sequence(data, raw, seq(7), 3, {"right": range(3)}, seed=15)  # shorter than a segment
    write_sequence(data, raw, seq(8), 12, {"right": range(12)}, seed=16)  # missing intrinsics
    (data / "camera_params" / "ZY20210800003").mkdir(parents=True)
    renamed = data / "handpose" / "refinehandpose_right" / "ZY20210800003/H1/C1/N08/S1/s01/T1"
    renamed.parent.mkdir(parents=True)
    (data / "handpose" / "refinehandpose_right" / seq(8)).rename(renamed)
    (data / "HOI4D_release" / "ZY20210800003/H1/C1/N08/S1/s01").mkdir(parents=True)
    (data / "HOI4D_release" / seq(8)).rename(data / "HOI4D_release" / "ZY20210800003/H1/C1/N08/S1/s01/T1")

    root = base / "run"
    result = run_cli(
        "run",
        "stage=decode",
        "dataset=hoi4d",
        f"paths.datasets.hoi4d={data}",
        f"paths.root={root}",
        "hand_model=mano",
        f"hand_model.path={mano_dir}",
        "ray.num_cpus=2",
        f"dataset.segment.num_frames={T}",
        f"dataset.preprocess.height={OUT_H}",
    )
    failures = {f["item"].split(":")[0]: f["error"] for f in art.read_failures(root / "segments")}
    return {
        "result": result,
        "store": SegmentStore(root / "segments"),
        "failures": failures,
        "data": data,
        "mano_dir": mano_dir,
        "stored": stored,
        "raw": raw,
        "models": models,
        "seq": seq,
        "base": base,
    }


def _rows(store, sid):
    return sorted(store.hands_for(sid).to_pylist(), key=lambda r: (r["frame"], r["side"]))


def test_segments_split_and_intrinsics(decoded):
    assert decoded["result"].returncode == 1, decoded["result"].stderr
    cams = {c["segment_id"]: c for c in decoded["store"].cameras().to_pylist()}
    names = list(GOOD)
    assert sorted(cams) == sorted(f"hoi4d/{n}/{s:06d}" for n in names for s in (0, 5))
    assert {c["split"] for c in cams.values()} == {"test"}
    c = cams[f"hoi4d/{names[1]}/000005"]
    assert (c["width"], c["height"], c["fps"]) == (OUT_W, OUT_H, 15.0)
    k, sx, sy = K["ZY20210800002"], OUT_W / W, OUT_H / H
    assert (c["fx"], c["fy"], c["cx"], c["cy"]) == pytest.approx(
        (k[0, 0] * sx, k[1, 1] * sy, k[0, 2] * sx, k[1, 2] * sy)
    )
    grid, row = decoded["store"].index()[c["segment_id"]]
    assert grid == f"{T}x128x224"  # padded to multiples of 16; metrics use 214x120


def test_annotated_frames_only_and_frame_alignment(decoded):
    """Rows exist exactly where pickles do: right hand with a gap, left hand on frames 3..8."""
    store = decoded["store"]
    for name, labels in GOOD.items():
        got = {(r["frame"] + start, r["side"]) for start in (0, 5) for r in _rows(store, f"hoi4d/{name}/{start:06d}")}
        want = {(t, side) for side, ts in labels.items() for t in ts if t < 10}
        assert got == want, name


def _blob_centroid(frame, u, v, radius=7):
    gray = frame[..., 1].astype(np.float64)
    r0, c0 = int(round(v)) - radius, int(round(u)) - radius
    win = np.clip(gray[max(r0, 0) : r0 + 2 * radius + 1, max(c0, 0) : c0 + 2 * radius + 1] - 15.0, 0, None)
    assert win.sum() > 200, f"no blob near ({u:.1f}, {v:.1f})"
    ys, xs = np.mgrid[0 : win.shape[0], 0 : win.shape[1]]
    return float((xs * win).sum() / win.sum() + max(c0, 0)), float((ys * win).sum() / win.sum() + max(r0, 0))


def test_projected_wrists_land_on_the_painted_blobs(decoded):
    store, errors = decoded["store"], []
    for c in store.cameras().to_pylist():
        grid, row = store.index()[c["segment_id"]]
        frames = store.read_segment(grid, row)
        for r in _rows(store, c["segment_id"]):
            x, y, z = np.asarray(r["joints3d"]).reshape(21, 3)[0]
            u, v = c["fx"] * x / z + c["cx"], c["fy"] * y / z + c["cy"]
            bu, bv = _blob_centroid(frames[r["frame"]], u, v)
            errors.append(np.hypot(bu - u, bv - v))
    # Every annotated frame of the kept segments (frames 0..9): 10 + 6 right/left, then 8 right.
    assert len(errors) == sum(t < 10 for labels in GOOD.values() for ts in labels.values() for t in ts) == 24
    assert max(errors) < 0.6, max(errors)  # measured ~0.27 (mp4v + resize pixel-centre offset)


def test_camera_frame_mano_matches_an_independent_computation(decoded):
    """manopth semantics: the hand rotates about J0(β) (raw file, no left fix) and `trans` is added,
    so the wrist is the designed track; joints/vertices = our model's root-relative output + wrist."""
    store, raw, models = decoded["store"], decoded["raw"], decoded["models"]
    name = list(GOOD)[0]
    rows = [r for s in (0, 5) for r in ({**x, "t": x["frame"] + s} for x in _rows(store, f"hoi4d/{name}/{s:06d}"))]
    for side in ("left", "right"):
        got = [r for r in rows if r["side"] == side]
        pose = np.stack([decoded["stored"][name][side][r["t"]][0] for r in got]).astype(np.float64)
        beta = np.stack([decoded["stored"][name][side][r["t"]][1] for r in got]).astype(np.float64)
        wrist = np.stack([decoded["stored"][name][side][r["t"]][2] for r in got])
        orient = axis_angle_to_matrix(pose[:, :3])
        hand_pose = axis_angle_to_matrix(pose[:, 3:].reshape(-1, 15, 3))
        with torch.no_grad():
            out = models[side](torch.from_numpy(orient), torch.from_numpy(hand_pose), torch.from_numpy(beta))

        def table(k, *s):
            return np.array([r[k] for r in got]).reshape(len(got), *s)

        np.testing.assert_allclose(table("joints3d", 21, 3)[:, 0], wrist, atol=1e-5)
        np.testing.assert_allclose(table("joints3d", 21, 3), out.joints.numpy() + wrist[:, None], atol=1e-5)
        np.testing.assert_allclose(table("vertices", 778, 3), out.vertices.numpy() + wrist[:, None], atol=1e-5)
        np.testing.assert_allclose(table("global_orient", 3, 3), orient, atol=1e-6)
        np.testing.assert_allclose(table("hand_pose", 15, 3, 3), hand_pose, atol=1e-6)
        np.testing.assert_allclose(table("betas", 10), beta, atol=1e-7)
    # The left check is sensitive: the fixed and unfixed rest wrists differ here.
    fixed = dict(raw["left"], shapedirs=models["left"].shapedirs.numpy())
    assert np.abs(j0_raw(raw["left"], beta[:1]) - j0_raw(fixed, beta[:1])).max() > 5e-4


def test_missing_video_is_reported_by_name(decoded):
    assert "N02/S1/s01/T1/align_rgb/image.mp4: missing" in decoded["failures"][f"hoi4d/{decoded['seq'](2)}"]


def test_truncated_video_is_reported_by_name(decoded):
    error = decoded["failures"][f"hoi4d/{decoded['seq'](3)}"]
    assert "N03/S1/s01/T1/align_rgb/image.mp4: cannot be opened as a video" in error


def test_corrupt_pickles_are_reported_by_name(decoded):
    garbled = decoded["failures"][f"hoi4d/{decoded['seq'](4)}"]
    assert "N04/S1/s01/T1/6.pickle: cannot read it as an HOI4D hand pose pickle" in garbled
    short_pose = decoded["failures"][f"hoi4d/{decoded['seq'](5)}"]
    assert "N05/S1/s01/T1/2.pickle: poseCoeff has 1 value(s), expected 48" in short_pose


def test_mismatched_frame_counts_are_reported_by_name(decoded):
    error = decoded["failures"][f"hoi4d/{decoded['seq'](6)}"]
    assert "N06/S1/s01/T1/align_rgb/image.mp4: has 12 frames but" in error
    assert "N06/S1/s01/T1/15.pickle labels frame 15" in error


def test_short_sequence_and_missing_intrinsics(decoded):
    failures = decoded["failures"]
    assert (
        f"N07/S1/s01/T1/align_rgb/image.mp4: has 3 frame(s), fewer than one segment of {T}"
        in failures[f"hoi4d/{decoded['seq'](7)}"]
    )
    assert "camera_params/ZY20210800003/intrin.npy: missing" in failures["hoi4d/ZY20210800003/H1/C1/N08/S1/s01/T1"]
    assert len(failures) == 7, failures


def test_check_script_agrees_with_the_stored_2d_keypoints(decoded):
    """The user-facing check: our projection vs the pickles' kps2D (written as the fitted hand's
    projected OpenPose joints here) — ~0 px read as OpenPose order, far off read as MANO order."""
    from vidihand.sources.hoi4d_check import preview

    out = decoded["base"] / "check.png"
    lines = preview(str(decoded["data"]), str(decoded["mano_dir"]), str(out), sequence=list(GOOD)[0], frames=3)
    summary = next(ln for ln in lines if ln.startswith("kps2D vs our projection"))
    as_openpose, as_mano = (float(x) for x in re.findall(r"([0-9.]+) px", summary))
    assert as_openpose < 0.01 and as_mano > 5.0, summary
    image = cv2.imread(str(out))
    assert image.shape == (H, 3 * W, 3)
    assert sum("right wrist" in ln for ln in lines) == 3


def test_seeded_train_test_split_option_for_the_in_domain_table(decoded):
    """HOI4D stays test-only by default; split=seeded holds out a seeded share of the sequences."""
    from vidihand.sources.base import SourceError, seeded_test_split
    from vidihand.sources.hoi4d import HOI4DSource

    data, mano = str(decoded["data"]), str(decoded["mano_dir"])
    held_out = HOI4DSource(data, mano).sequences()
    assert {i.split for i in held_out} == {"test"}
    infos = HOI4DSource(data, mano, split="seeded", test_fraction=0.5, split_seed=2).sequences()
    names = [i.sequence for i in infos]
    test = seeded_test_split(names, 0.5, 2)
    assert {i.sequence: i.split for i in infos} == {n: ("test" if n in test else "train") for n in names}
    assert 0 < len(test) < len(names)
    with pytest.raises(SourceError, match="split='val'; allowed"):
        HOI4DSource(data, mano, split="val")
