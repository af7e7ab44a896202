"""ARCTIC source: a fixture in ARCTIC's real on-disk layout (raw_seqs .npy dicts, distorted ego
JPEGs, meta/misc.json, splits_json), decoded through the real CLI.

The fixture designs each hand's camera-frame wrist track first, then derives the world-frame
MANO translation ARCTIC would store (trans = R_w2cᵀ(wrist − T) − J0(β)), and paints a Gaussian
blob at the *distorted* projection of every wrist into the raw JPEGs. After decode (undistort,
trim, ioi_offset alignment, resize) the blobs must sit where the ground-truth joints project with
the cameras table's intrinsics, and every segment's `start_frame + frame` is the ARCTIC annotation
row (`vidx = image − ioi_offset`) of the labels it carries.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import run_cli

from cache_schema import artifact as art
from cache_schema import tables
from cache_schema.segments import SegmentStore
from vidihand.hands.geometry import axis_angle_to_matrix
from vidihand.hands.mano import load_hand_models, load_mano_pickle
from vidihand.hands.synthetic import write_synthetic_mano
from vidihand.sources.lenses import RationalUndistorter, rational_distort, rational_undistortion_maps

W, H = 280, 200  # raw ego frames (ARCTIC's 2800x2000 aspect)
OUT_H, OUT_W = 160, 224  # after decode's resize (scale 0.8)
T = 5  # frames per segment
K = np.array([[262.0, 0.0, 137.5], [0.0, 259.0, 101.25], [0.0, 0.0, 1.0]])
DIST8 = np.array([-0.35, 0.12, 0.0012, -0.0015, 0.0, 0.02, 0.0, 0.0])
IOI = 1
TRIM = 10


# --------------------------------------------------------------------------- fixture writers


def distorted_pixels(points_cam: np.ndarray) -> np.ndarray:
    """[N, 3] camera points → raw (distorted) pixels [N, 2], ARCTIC's distort_pts3d_all written out."""
    x1, y1 = points_cam[:, 0] / points_cam[:, 2], points_cam[:, 1] / points_cam[:, 2]
    d = DIST8
    r2 = x1**2 + y1**2
    rd = (1 + d[0] * r2 + d[1] * r2**2 + d[4] * r2**3) / (1 + d[5] * r2 + d[6] * r2**2 + d[7] * r2**3)
    x2 = x1 * rd + 2 * d[2] * x1 * y1 + d[3] * (r2 + 2 * x1**2)
    y2 = y1 * rd + 2 * d[3] * x1 * y1 + d[2] * (r2 + 2 * y1**2)
    return np.stack([K[0, 0] * x2 + K[0, 2], K[1, 1] * y2 + K[1, 2]], 1)


def blob_image(centers: np.ndarray, sigma: float = 2.0) -> np.ndarray:
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    img = np.zeros((H, W))
    for u, v in centers:
        img += 250.0 * np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * sigma**2))
    return np.repeat(np.clip(img, 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def j0_raw(raw: dict, betas: np.ndarray) -> np.ndarray:
    """Rest wrist of the MANO file as stored (no left fix), [N, 3]."""
    v = raw["v_template"][None] + np.einsum("nk,vck->nvc", betas, raw["shapedirs"])
    return np.einsum("v,nvc->nc", raw["J_regressor"][0], v)


def posed_in_world(params: dict, raw: dict, model, vidx: np.ndarray):
    """One side of the fixture's MANO file at rows `vidx`, posed in ARCTIC's world with smplx
    semantics: (orient [N,3,3], pose [N,15,3,3] with hands_mean added, betas [N,10],
    joints [N,21,3], vertices [N,778,3])."""
    import torch

    p = {k: np.asarray(v, np.float64) for k, v in params.items()}
    betas = np.broadcast_to(p["shape"], (len(vidx), 10)).copy()
    orient = axis_angle_to_matrix(p["rot"][vidx])
    pose = axis_angle_to_matrix((p["pose"][vidx] + raw["hands_mean"]).reshape(-1, 15, 3))
    with torch.no_grad():
        posed = model(torch.from_numpy(orient), torch.from_numpy(pose), torch.from_numpy(betas))
    wrist = j0_raw(raw, betas) + p["trans"][vidx]
    return orient, pose, betas, posed.joints.numpy() + wrist[:, None], posed.vertices.numpy() + wrist[:, None]


def world_to_cam(F: int, phase: float):
    """A moving chest camera: R [F,3,3], T [F,3] (X_cam = R X_w + T)."""
    axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    R = axis_angle_to_matrix(axis[None] * (0.2 + phase + 0.01 * np.arange(F))[:, None])
    Tc = np.array([0.1, -0.05, 0.3]) + 0.002 * np.arange(F)[:, None] * np.array([1.0, -0.5, 0.2])
    return R, Tc


def wrist_tracks(F: int) -> dict[str, np.ndarray]:
    """Designed camera-frame wrists: ~6 raw px of motion per frame, left hand left, right hand right;
    both stay inside the frame over all 30 rows of the trim_frames=0 fixture."""
    t = np.arange(F) - F / 2
    return {
        "right": np.stack([0.10 + 0.0115 * t, 0.05 + 0.001 * t, 0.5 + 0.002 * t], 1),
        "left": np.stack([-0.10 + 0.0115 * t, -0.03 - 0.001 * t, 0.55 - 0.002 * t], 1),
    }


def write_sequence(
    data: Path, raw: dict, sid: str, seq: str, F: int, seed: int, images: int | None = None, ioi: int = IOI
):
    """One sequence: F MANO/camera rows and `images` JPEGs (default F + ioi), image i painted with row i − ioi."""
    rng = np.random.default_rng(seed)
    R, Tc = world_to_cam(F, 0.05 * seed)
    wrists = wrist_tracks(F)
    mano = {}
    for side in ("left", "right"):
        shape = rng.normal(scale=1.0, size=10).astype(np.float32)
        world = np.einsum("fji,fj->fi", R, wrists[side] - Tc)  # Rᵀ(c − T)
        trans = world - j0_raw(raw[side], np.broadcast_to(shape.astype(np.float64), (F, 10)))
        mano[side] = {
            "rot": rng.normal(scale=0.6, size=(F, 3)).astype(np.float32),
            "pose": rng.normal(scale=0.2, size=(F, 45)).astype(np.float32),
            "trans": trans.astype(np.float32),
            "shape": shape,
            "fitting_err": np.abs(rng.normal(size=F)).astype(np.float32),
        }
    (data / "raw_seqs" / sid).mkdir(parents=True, exist_ok=True)
    np.save(data / "raw_seqs" / sid / f"{seq}.mano.npy", mano)
    ego = {
        "R_k_cam_np": R.astype(np.float32),
        "T_k_cam_np": Tc[:, :, None].astype(np.float32),
        "intrinsics": K.astype(np.float32),
        "dist8": DIST8.astype(np.float32),
        "ego_markers.ref": rng.normal(size=(4, 3)).astype(np.float32),
        "ego_markers.label": np.array(["m0", "m1", "m2", "m3"]),
        "R0": np.eye(3),
        "T0": np.zeros((3, 1)),
    }
    np.save(data / "raw_seqs" / sid / f"{seq}.egocam.dist.npy", ego)
    np.save(data / "raw_seqs" / sid / f"{seq}.object.npy", rng.normal(size=(F, 7)).astype(np.float32))
    folder = data / "images" / sid / seq / "0"
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(F + ioi if images is None else images):  # images outnumber labels, as in ARCTIC
        vidx = i - ioi
        centers = [distorted_pixels(wrists[s][vidx][None])[0] for s in ("left", "right")] if 0 <= vidx < F else []
        cv2.imwrite(
            str(folder / f"{i:05d}.jpg"), blob_image(np.array(centers).reshape(-1, 2)), [cv2.IMWRITE_JPEG_QUALITY, 97]
        )
    return mano, ego


def write_mano_with_left_bug(folder: Path) -> Path:
    """A synthetic MANO pair whose left shapedirs carry the official files' sign bug (x-row equal
    to the right's), so the loader's fix and ARCTIC's unfixed wrist J0(β) differ."""
    write_synthetic_mano(folder, seed=3)
    left = load_mano_pickle(folder / "MANO_LEFT.pkl")
    left["shapedirs"] = left["shapedirs"].copy()
    left["shapedirs"][:, 0, :] *= -1
    (folder / "MANO_LEFT.pkl").write_bytes(pickle.dumps(left, protocol=2))
    return folder


def write_meta(data: Path, ioi: dict[str, int]) -> None:
    """meta/misc.json ({subject: ioi_offset}) and splits_json/protocol_p2.json."""
    (data / "meta").mkdir(parents=True)
    misc = {
        sid: {
            "ioi_offset": offset,
            "image_size": [[W, H]] + [[2000, 2800]] * 8,
            "gender": "female",
            "world2cam": np.tile(np.eye(4), (8, 1, 1)).tolist(),
            "intris_mat": np.tile(K, (8, 1, 1)).tolist(),
        }
        for sid, offset in ioi.items()
    }
    (data / "meta" / "misc.json").write_text(json.dumps(misc))
    (data / "splits_json").mkdir()
    (data / "splits_json" / "protocol_p2.json").write_text(
        json.dumps({"train": ["s01/box_grab_01"], "val": ["s05/box_use_01"], "test": ["s03/box_grab_01"]})
    )


def decode(base: Path, mano_dir: Path, root: Path, *overrides: str):
    """The real CLI's decode of the fixture under `base`: (result, store, {sequence: failure})."""
    result = run_cli(
        "run",
        "stage=decode",
        "dataset=arctic",
        f"paths.datasets.arctic={base}",
        f"paths.root={root}",
        "hand_model=mano",
        f"hand_model.path={mano_dir}",
        "ray.num_cpus=2",
        f"dataset.segment.num_frames={T}",
        f"dataset.preprocess.height={OUT_H}",
        *overrides,
    )
    failures = {f["item"].split(":")[0]: f["error"] for f in art.read_failures(root / "segments")}
    return result, SegmentStore(root / "segments"), failures


@pytest.fixture(scope="module")
def decoded(tmp_path_factory):
    base = tmp_path_factory.mktemp("arctic")
    mano_dir = write_mano_with_left_bug(base / "mano")
    raw = {s: load_mano_pickle(mano_dir / f"MANO_{s.upper()}.pkl") for s in ("left", "right")}
    data = base / "arctic_data" / "data"  # the layout ARCTIC's unzip script leaves
    write_meta(data, {sid: IOI for sid in ("s01", "s02", "s05")})
    F = 32  # images 10..21 are kept (trim 10): 12 frames → 2 segments of 5, tail of 2 dropped
    seqs = {
        "s01/box_grab_01": write_sequence(data, raw, "s01", "box_grab_01", F, seed=1),
        "s05/box_use_01": write_sequence(data, raw, "s05", "box_use_01", F, seed=2),
    }
    # One broken sequence per robustness case; every other sequence must still decode.
    write_sequence(data, raw, "s02", "nocam_grab_01", F, seed=3)
    (data / "raw_seqs" / "s02" / "nocam_grab_01.egocam.dist.npy").unlink()
    write_sequence(data, raw, "s02", "cutjpeg_grab_01", F, seed=4)
    jpeg = data / "images" / "s02" / "cutjpeg_grab_01" / "0" / "00013.jpg"
    jpeg.write_bytes(jpeg.read_bytes()[:400])
    write_sequence(data, raw, "s02", "badpickle_grab_01", F, seed=5)
    npy = data / "raw_seqs" / "s02" / "badpickle_grab_01.mano.npy"
    blob = npy.read_bytes()
    npy.write_bytes(blob[:128] + bytes(255 - b for b in blob[128:400]) + blob[400:])  # pickle stream garbled
    write_sequence(data, raw, "s02", "fewimages_grab_01", F, seed=6, images=18)  # labels need images up to 21
    write_sequence(data, raw, "s02", "camcount_grab_01", F, seed=7)
    cam = np.load(data / "raw_seqs" / "s02" / "camcount_grab_01.egocam.dist.npy", allow_pickle=True).item()
    cam["R_k_cam_np"], cam["T_k_cam_np"] = cam["R_k_cam_np"][: F - 3], cam["T_k_cam_np"][: F - 3]
    np.save(data / "raw_seqs" / "s02" / "camcount_grab_01.egocam.dist.npy", cam)
    write_sequence(data, raw, "s02", "short_grab_01", 2 * TRIM + 4, seed=8)  # 4 usable frames < one segment

    root = base / "run"
    result, store, failures = decode(base, mano_dir, root)  # the default trim (10)
    return {
        "result": result,
        "store": store,
        "failures": failures,
        "seqs": seqs,
        "raw": raw,
        "models": load_hand_models(mano_dir),
        "F": F,
        "base": base,
        "mano_dir": mano_dir,
        "root": root,
    }


# --------------------------------------------------------------------------- tests


def _rows(store, sid):
    return sorted(store.hands_for(sid).to_pylist(), key=lambda r: (r["frame"], r["side"]))


def test_splits_segments_and_intrinsics(decoded):
    assert decoded["result"].returncode == 1, decoded["result"].stderr  # the broken sequences fail
    cams = {c["segment_id"]: c for c in decoded["store"].cameras().to_pylist()}
    # Numbered by ARCTIC annotation row: our frame 0 is image TRIM = row TRIM − IOI = 9.
    assert sorted(cams) == [
        "arctic/s01/box_grab_01/000009",
        "arctic/s01/box_grab_01/000014",
        "arctic/s05/box_use_01/000009",
        "arctic/s05/box_use_01/000014",
    ]
    # Official train → train, official val → our test.
    assert {c["sequence"]: c["split"] for c in cams.values()} == {"s01/box_grab_01": "train", "s05/box_use_01": "test"}
    c = cams["arctic/s01/box_grab_01/000014"]
    assert (c["width"], c["height"], c["fps"]) == (OUT_W, OUT_H, 30.0)
    s = OUT_H / H
    assert (c["fx"], c["fy"], c["cx"], c["cy"]) == pytest.approx((K[0, 0] * s, K[1, 1] * s, K[0, 2] * s, K[1, 2] * s))
    # 2 frames per segment x 2 hands, every frame annotated.
    assert len(decoded["store"].hands_for("arctic/s05/box_use_01/000014")) == 2 * T


def _blob_centroid(frame: np.ndarray, u: float, v: float, radius: int = 6) -> tuple[float, float]:
    gray = frame[..., 1].astype(np.float64)
    r0, c0 = int(round(v)) - radius, int(round(u)) - radius
    win = np.clip(gray[max(r0, 0) : r0 + 2 * radius + 1, max(c0, 0) : c0 + 2 * radius + 1] - 12.0, 0, None)
    assert win.sum() > 200, f"no blob near ({u:.1f}, {v:.1f})"
    ys, xs = np.mgrid[0 : win.shape[0], 0 : win.shape[1]]
    return float((xs * win).sum() / win.sum() + max(c0, 0)), float((ys * win).sum() / win.sum() + max(r0, 0))


def _blob_errors(store) -> list[float]:
    """Pixel distance of every decoded GT wrist (projected with the cameras table's K) from the blob
    painted at its distorted raw position."""
    errors = []
    for c in store.cameras().to_pylist():
        grid, row = store.index()[c["segment_id"]]
        frames = store.read_segment(grid, row)
        assert frames.shape == (T, OUT_H, 224, 3)  # 224 is already a multiple of 16: no padding
        for r in _rows(store, c["segment_id"]):
            x, y, z = np.asarray(r["joints3d"]).reshape(21, 3)[0]
            u, v = c["fx"] * x / z + c["cx"], c["fy"] * y / z + c["cy"]
            bu, bv = _blob_centroid(frames[r["frame"]], u, v)
            errors.append(np.hypot(bu - u, bv - v))
    return errors


def test_projected_wrists_land_on_the_painted_blobs(decoded):
    """Undistortion, trimming, ioi_offset and resize together: the GT wrist of every decoded frame
    projects (cameras-table K) onto the blob painted at its distorted raw position, to a pixel.
    A one-frame misalignment would miss by ~5 px."""
    errors = _blob_errors(decoded["store"])
    assert len(errors) == 4 * 2 * T
    assert max(errors) < 0.5, max(errors)  # measured ~0.16 (JPEG + resize pixel-centre offset)


def test_world_to_camera_matches_an_independent_computation(decoded):
    """Camera-frame joints, vertices, orientation, pose and wrist against: the hand posed in the
    world with ARCTIC's parameters (smplx semantics, wrist at J0(β) + trans), then moved rigidly."""
    store, raw, models, F = decoded["store"], decoded["raw"], decoded["models"], decoded["F"]
    mano, ego = decoded["seqs"]["s05/box_use_01"]

    for start in (TRIM - IOI, TRIM - IOI + T):  # segment ids count annotation rows
        rows = _rows(store, f"arctic/s05/box_use_01/{start:06d}")
        for side in ("left", "right"):
            got = [r for r in rows if r["side"] == side]
            vidx = start + np.array([r["frame"] for r in got])
            orient_w, pose, betas, joints_w, verts_w = posed_in_world(mano[side], raw[side], models[side], vidx)
            R, Tc = ego["R_k_cam_np"][vidx].astype(np.float64), ego["T_k_cam_np"][vidx, :, 0].astype(np.float64)
            joints_c = np.einsum("nij,nkj->nki", R, joints_w) + Tc[:, None]
            verts_c = np.einsum("nij,nkj->nki", R, verts_w) + Tc[:, None]

            def table(k, *s):
                return np.array([r[k] for r in got]).reshape(len(got), *s)

            np.testing.assert_allclose(table("joints3d", 21, 3), joints_c, atol=2e-6)
            np.testing.assert_allclose(table("vertices", 778, 3), verts_c, atol=2e-6)
            np.testing.assert_allclose(table("global_orient", 3, 3), R @ orient_w, atol=1e-6)
            np.testing.assert_allclose(table("hand_pose", 15, 3, 3), pose, atol=1e-6)
            np.testing.assert_allclose(table("betas", 10), betas, atol=1e-7)
            # The designed wrist track, exactly: the wrist-offset correction is right.
            np.testing.assert_allclose(table("joints3d", 21, 3)[:, 0], wrist_tracks(F)[side][vidx], atol=1e-5)


def test_camera_poses_carry_the_labels_back_to_arctics_world(decoded):
    """The segment store's camera pose of each segment frame is the inverse of the egocam file's
    world → camera motion of that annotation row: applied to the camera-frame ground truth it gives
    the hand posed in ARCTIC's world with the sequence's own MANO parameters (smplx semantics)."""
    store, raw, models = decoded["store"], decoded["raw"], decoded["models"]
    mano, ego = decoded["seqs"]["s05/box_use_01"]
    cams = [c for c in store.cameras().to_pylist() if c["sequence"] == "s05/box_use_01"]
    poses = store.camera_poses(store.cameras())
    assert poses.num_rows == 4 * T  # every frame of every segment, both sequences
    R_pose, t_pose = tables.camera_pose_arrays(poses)
    pose_row = {k: i for i, k in enumerate(zip(*(poses.column(c).to_pylist() for c in ("segment_id", "frame"))))}
    for c in cams:
        rows = _rows(store, c["segment_id"])
        for side in ("left", "right"):
            got = [r for r in rows if r["side"] == side]
            vidx = c["start_frame"] + np.array([r["frame"] for r in got])
            joints_w = posed_in_world(mano[side], raw[side], models[side], vidx)[3]
            i = np.array([pose_row[(c["segment_id"], r["frame"])] for r in got])
            R = ego["R_k_cam_np"][vidx].astype(np.float64)
            np.testing.assert_allclose(R_pose[i], np.swapaxes(R, 1, 2), atol=1e-7)  # the egocam file's, inverted
            joints_c = np.array([r["joints3d"] for r in got]).reshape(len(got), 21, 3)
            world = np.einsum("nij,nkj->nki", R_pose[i], joints_c) + t_pose[i][:, None]
            np.testing.assert_allclose(world, joints_w, atol=3e-6)


def _annotation_rows(store, cams: list[dict], mano: dict, raw: dict, F: int) -> set[int]:
    """The rows `start_frame + frame` of every label in `cams`' segments, each checked against the
    fixture's MANO file: its hand pose is that row's (pose + hands_mean) and its wrist that row's
    designed track (a row off by one misses by ~1 cm)."""
    seen = set()
    for c in cams:
        for r in store.hands_for(c["segment_id"]).to_pylist():
            vidx, side = c["start_frame"] + r["frame"], r["side"]
            pose = np.asarray(mano[side]["pose"][vidx], np.float64) + raw[side]["hands_mean"]
            np.testing.assert_allclose(
                np.reshape(r["hand_pose"], (15, 3, 3)), axis_angle_to_matrix(pose.reshape(15, 3)), atol=1e-6
            )
            np.testing.assert_allclose(np.reshape(r["joints3d"], (21, 3))[0], wrist_tracks(F)[side][vidx], atol=1e-5)
            seen.add(vidx)
    return seen


def test_start_frame_plus_frame_is_the_annotation_row(decoded):
    """Default trim (10) and ioi_offset 1: our frame 0 is image 10, annotation row 9; segments
    start at rows 9 and 14 and every label they carry is row start_frame + frame."""
    store = decoded["store"]
    for seq in ("s01/box_grab_01", "s05/box_use_01"):
        cams = [c for c in store.cameras().to_pylist() if c["sequence"] == seq]
        assert sorted(c["start_frame"] for c in cams) == [TRIM - IOI, TRIM - IOI + T]
        rows = _annotation_rows(store, cams, decoded["seqs"][seq][0], decoded["raw"], decoded["F"])
        assert rows == set(range(TRIM - IOI, TRIM - IOI + 2 * T))
    # Both choices are in the store's provenance: the trim from conf/dataset/arctic.yaml (not passed
    # on the command line) and the numbering.
    part = art.read_meta(decoded["root"] / "segments").provenance_inputs["parts"]["arctic"]
    assert part["kwargs"]["trim_frames"] == TRIM
    assert part["frame_offsets"]["s01/box_grab_01"] == part["frame_offsets"]["s05/box_use_01"] == TRIM - IOI


def test_left_wrist_uses_the_unfixed_model_arctic_fitted_with(decoded):
    """With the buggy left file the fixed and unfixed J0(β) differ by millimetres; the wrist test
    above holds only with the unfixed one (ARCTIC's smplx layer applies no fix)."""
    raw, models = decoded["raw"], decoded["models"]
    betas = np.asarray(decoded["seqs"]["s05/box_use_01"][0]["left"]["shape"], np.float64)[None]
    fixed = dict(raw["left"], shapedirs=models["left"].shapedirs.numpy())
    assert np.abs(j0_raw(raw["left"], betas) - j0_raw(fixed, betas)).max() > 5e-4


def test_missing_file_is_reported_by_name(decoded):
    assert "nocam_grab_01.egocam.dist.npy: missing" in decoded["failures"]["arctic/s02/nocam_grab_01"]


def test_truncated_jpeg_is_reported_by_name(decoded):
    error = decoded["failures"]["arctic/s02/cutjpeg_grab_01"]
    assert "cutjpeg_grab_01/0/00013.jpg: truncated JPEG" in error


def test_corrupt_pickle_is_reported_by_name(decoded):
    error = decoded["failures"]["arctic/s02/badpickle_grab_01"]
    assert "badpickle_grab_01.mano.npy: cannot read it as an ARCTIC MANO parameter file" in error


def test_mismatched_frame_counts_are_reported_by_name(decoded):
    few = decoded["failures"]["arctic/s02/fewimages_grab_01"]
    assert "fewimages_grab_01/0: fewimages_grab_01.mano.npy has 32 frames" in few
    assert "00018.jpg" in few and "disagree" in few
    cams = decoded["failures"]["arctic/s02/camcount_grab_01"]
    assert "camcount_grab_01.egocam.dist.npy: has 29 camera frames but camcount_grab_01.mano.npy has 32" in cams


def test_sequence_shorter_than_a_segment_is_reported(decoded):
    error = decoded["failures"]["arctic/s02/short_grab_01"]
    assert "short_grab_01.mano.npy: has 4 frame(s), fewer than one segment of 5" in error
    assert set(decoded["failures"]) == {
        f"arctic/s02/{n}_grab_01" for n in ("nocam", "cutjpeg", "badpickle", "fewimages", "camcount", "short")
    }
    assert "short_grab_01" in decoded["result"].stderr


def test_undistortion_maps_match_opencv():
    mx, my = rational_undistortion_maps(K, DIST8, W, H)
    cx, cy = cv2.initUndistortRectifyMap(K, DIST8, None, K, (W, H), cv2.CV_32FC1)
    assert np.abs(mx - cx).max() < 2e-3 and np.abs(my - cy).max() < 2e-3
    # And the forward model is ARCTIC's: a distorted blob comes back to its pinhole projection.
    p = np.array([[0.12, -0.07, 0.6]])
    img = blob_image(distorted_pixels(p))
    out = RationalUndistorter(K, DIST8, W, H)(img)
    u, v = K[0, 0] * p[0, 0] / p[0, 2] + K[0, 2], K[1, 1] * p[0, 1] / p[0, 2] + K[1, 2]
    bu, bv = _blob_centroid(out, u, v)
    assert np.hypot(bu - u, bv - v) < 0.1
    np.testing.assert_allclose(rational_distort(np.array([[0.0, 0.0]]), DIST8), [[0.0, 0.0]])


def test_check_script_draws_and_prints_the_wrist_pixels(decoded):
    from vidihand.sources.arctic_check import preview

    out = decoded["base"] / "check.png"
    lines = preview(str(decoded["base"]), str(decoded["mano_dir"]), str(out), sequence="s05/box_use_01", frames=2)
    assert lines[0].startswith("s05/box_use_01 (test): 12 frames from image 00010.jpg, ioi_offset 1")
    assert "annotation rows 9…20" in lines[0]
    first = next(ln for ln in lines if "frame    0" in ln and "right" in ln)
    c = wrist_tracks(decoded["F"])["right"][TRIM - IOI]  # image 10 shows annotation frame 9
    u, v = K[0, 0] * c[0] / c[2] + K[0, 2], K[1, 1] * c[1] / c[2] + K[1, 2]
    assert f"({u:7.1f}, {v:7.1f}) px" in first, (first, u, v)
    assert cv2.imread(str(out)).shape == (H, 2 * W, 3)


# --------------------------------------------------------------------------- trim_frames=0

IOI2 = 2  # this fixture's subject
F2 = 30  # rows per sequence, a multiple of T: every labelled frame fills whole segments
FOLDERS = {  # sequence: images in its folder
    "s01/all_grab_01": F2 + IOI2,  # images up to F + ioi − 1: every row has its image
    "s01/plusone_grab_01": F2 + 1,  # one image more than rows (arctic#13): rows 0…F − 2
    "s01/exact_grab_01": F2,  # exactly F images: rows 0…F − 1 − ioi, today's bound
}


@pytest.fixture(scope="module")
def untrimmed(tmp_path_factory):
    base = tmp_path_factory.mktemp("arctic_untrimmed")
    mano_dir = write_mano_with_left_bug(base / "mano")
    raw = {s: load_mano_pickle(mano_dir / f"MANO_{s.upper()}.pkl") for s in ("left", "right")}
    data = base / "data"
    write_meta(data, {"s01": IOI2})
    seqs = {
        name: write_sequence(data, raw, *name.split("/"), F2, seed=10 + n, images=images, ioi=IOI2)
        for n, (name, images) in enumerate(FOLDERS.items())
    }
    root = base / "run"
    result, store, failures = decode(base, mano_dir, root, "dataset.kwargs.trim_frames=0")
    return {"result": result, "store": store, "failures": failures, "seqs": seqs, "raw": raw}, base, mano_dir


def test_no_trim_keeps_every_labelled_frame_whose_image_exists(untrimmed):
    """trim_frames=0: a folder with images up to F + ioi − 1 gives all F rows (6 segments of 5, where
    the old end bound min(F, F + ioi) kept F − ioi = 28 rows, 5 segments); one with F + 1 images
    gives F − 1 rows; one with exactly F images keeps today's bound, F − ioi rows."""
    run, _, _ = untrimmed
    assert run["result"].returncode == 0, run["result"].stderr
    store = run["store"]
    expected_rows = {"s01/all_grab_01": F2, "s01/plusone_grab_01": F2 - 1, "s01/exact_grab_01": F2 - IOI2}
    part = art.read_meta(store.root).provenance_inputs["parts"]["arctic"]
    assert {s[0]: s[2] for s in part["sequences"]} == expected_rows
    assert part["kwargs"]["trim_frames"] == 0
    assert "frame_offsets" not in part  # our frame 0 is image ioi = row 0: numbering unchanged
    for seq, n in expected_rows.items():
        cams = [c for c in store.cameras().to_pylist() if c["sequence"] == seq]
        assert sorted(c["start_frame"] for c in cams) == list(range(0, n // T * T, T))
        assert _annotation_rows(store, cams, run["seqs"][seq][0], run["raw"], F2) == set(range(n // T * T))
    errors = _blob_errors(store)  # the images past F − 1 are read and show the rows they label
    assert len(errors) == 2 * (F2 + 5 * T + 5 * T)
    assert max(errors) < 0.5, max(errors)


def test_default_trim_numbers_from_row_trim_minus_ioi(untrimmed):
    """The same folders with the default trim: ARCTIC's split builder window, images [10, F − 10),
    whatever the folder holds past F; our frame 0 is row 10 − 2 = 8 and read_hands labels row 8 + t."""
    run, base, mano_dir = untrimmed
    from vidihand.sources.arctic import ArcticSource

    source = ArcticSource(str(base), str(mano_dir))
    for info in source.sequences():
        assert (info.num_frames, info.frame_offset, info.extra["first_image"]) == (F2 - 2 * TRIM, TRIM - IOI2, TRIM)
        mano = run["seqs"][info.sequence][0]
        for h in source.read_hands(info)[::7]:
            want = axis_angle_to_matrix(
                (
                    np.asarray(mano[h.side]["pose"][info.frame_offset + h.frame], np.float64)
                    + run["raw"][h.side]["hands_mean"]
                ).reshape(15, 3)
            )
            np.testing.assert_allclose(h.hand_pose, want, atol=1e-6)


def test_negative_trim_is_refused():
    from vidihand.sources.arctic import ArcticSource
    from vidihand.sources.base import SourceError

    with pytest.raises(SourceError, match="trim_frames=-1"):
        ArcticSource("/nowhere", "/nowhere", trim_frames=-1)
