"""The trained-model bundle (`export`) and inference on the user's videos (`infer`), through the CLI
on a small synthetic run (tiny backbone, tiny decoder trained for a few steps)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from helpers import run_cli

from cache_schema import artifact as art
from cache_schema import tables
from vidihand.hands.geometry import axis_angle_to_matrix
from vidihand.sources.base import SourceError

SMALL = [
    "dataset.kwargs.num_sequences=4",
    "dataset.kwargs.frames_per_sequence=9",
    "dataset.kwargs.width=80",
    "dataset.kwargs.height=64",
    "dataset.kwargs.test_fraction=0.25",
    "dataset.segment.num_frames=9",
    "dataset.preprocess.height=64",
    "extract.sampler.num_steps=3",
    "extract.taps=[L15_s2]",
    "decoder.tap=L15_s2",
    "decoder.train.batch_size=2",
    "decoder.train.steps=2",
    "decoder.train.checkpoint_every=2",
    "decoder.train.log_every=1",
    "ray.num_cpus=2",
    "finetune.enabled=false",
]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("infer") / "run"
    for stage in ("decode", "extract", "train_decoder", "export"):
        result = run_cli("run", f"stage={stage}", f"paths.root={root}", *SMALL)
        assert result.returncode == 0, stage + result.stdout + result.stderr[-3000:]
    return root


def test_export_writes_a_self_describing_bundle(trained):
    model = trained / "model"
    bundle = json.loads((model / "bundle.json").read_text())
    assert set(bundle["files"]) == {"decoder.safetensors", "prompt_embedding.safetensors"}  # no fine-tune ran
    for name, sha in bundle["files"].items():
        assert art.file_sha256(model / name) == sha
    ckpt = sorted((trained / "decoders" / "L15_s2" / "checkpoints").glob("step_*"))[-1] / "model.safetensors"
    assert art.file_sha256(ckpt) == bundle["files"]["decoder.safetensors"]
    features = art.read_meta(trained / "features").provenance_inputs
    assert bundle["backbone"] == features["backbone"] and bundle["backbone"]["vace_checkpoint_sha256"] is None
    assert bundle["sampler"]["num_steps"] == 3 and bundle["sampler"]["schedule"] == features["sampler"]["schedule"]
    assert bundle["tap"] == "L15_s2" and bundle["segment"] == {"num_frames": 9}
    assert bundle["preprocess"] == {"height": 64, "pad_multiple": 16}
    assert bundle["decoder"]["preset"] == "tiny" and bundle["decoder"]["in_channels"] == 32
    assert bundle["conventions"]["sides"] == ["left", "right"] and bundle["training"]["steps"] == 2
    assert (
        bundle["hand_model_sha256"]
        == art.read_meta(trained / "decoders" / "L15_s2").provenance_inputs["hand_model_sha256"]
    )
    status = run_cli("status", f"paths.root={trained}", *SMALL).stdout
    assert "export         complete" in status
    again = run_cli("run", "stage=export", f"paths.root={trained}", *SMALL)
    assert again.returncode == 0 and (model / "bundle.json").read_text() == json.dumps(bundle, indent=1, sort_keys=True)


def test_windows_cover_every_frame_once():
    from vidihand.inference import Window, plan_windows, window_frames

    windows = plan_windows(100, 17)
    assert [w.start for w in windows] == [0, 17, 34, 51, 68, 83]  # the last one ends on frame 99
    assert windows[-1] == Window(83, 17, 85, 100)  # frames 83, 84 keep the earlier window's prediction
    kept = [f for w in windows for f in range(w.keep_from, w.keep_to)]
    assert kept == list(range(100))
    assert plan_windows(34, 17) == [Window(0, 17, 0, 17), Window(17, 17, 17, 34)]  # no overlap needed
    short = plan_windows(5, 17)
    assert short == [Window(0, 17, 0, 5)]
    frames = np.arange(5)[:, None, None, None] * np.ones((1, 2, 2, 3), np.uint8)
    padded = window_frames(frames, short[0])
    assert padded.shape == (17, 2, 2, 3) and (padded[5:] == 4).all() and (padded[:5] == frames).all()


def test_intrinsics_are_resolved_in_order(tmp_path):
    from vidihand.inference import DEFAULT_HFOV_DEG, resolve_intrinsics

    video = tmp_path / "clip.mp4"
    k, source = resolve_intrinsics(video, 640, 480)
    assert source == "default" and k.cx == 320 and k.cy == 240
    assert k.fx == pytest.approx(320 / np.tan(np.radians(DEFAULT_HFOV_DEG) / 2))
    k, source = resolve_intrinsics(video, 640, 480, hfov_deg=90)
    assert source == "hfov" and k.fx == pytest.approx(320.0)
    k, source = resolve_intrinsics(video, 640, 480, {"fx": 500, "fy": 510, "cx": 300, "cy": 200}, hfov_deg=90)
    assert source == "explicit" and (k.fx, k.fy, k.cx, k.cy) == (500, 510, 300, 200)
    (tmp_path / "clip.json").write_text(json.dumps({"fx": 400, "fy": 420, "cx": 310, "cy": 230}))
    k, source = resolve_intrinsics(video, 640, 480, {"fx": 500, "fy": 510, "cx": 300, "cy": 200})
    assert source == "sidecar" and (k.fx, k.fy) == (400, 420)
    (tmp_path / "clip.json").write_text(json.dumps({"fx": 400, "fy": 420, "cx": 900, "cy": 230}))
    with pytest.raises(SourceError, match="clip.json: principal point"):
        resolve_intrinsics(video, 640, 480)


def test_bad_inputs_are_named(tmp_path):
    from vidihand.inference import read_input

    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(SourceError, match="notes.txt: unsupported extension"):
        read_input(tmp_path / "notes.txt")
    (tmp_path / "cut.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(64))
    with pytest.raises(SourceError, match="cut.mp4: "):
        read_input(tmp_path / "cut.mp4")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="empty: a folder without"):
        read_input(tmp_path / "empty")
    with pytest.raises(SourceError, match="gone.mp4: no such file"):
        read_input(tmp_path / "gone.mp4")


def write_clip(path, frames, fps=20.0):
    import cv2

    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        writer.write(f)
    writer.release()


def moving_frames(n, w, h, seed=0):
    """A smooth pattern drifting right (smooth, so that lossy codecs change it little)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    out = []
    for i in range(n):
        phase = 2 * np.pi * (x + 2 * i) / w
        channels = [np.sin(phase + c + seed) * np.cos(2 * np.pi * y / h + c) for c in (0.0, 2.0, 4.0)]
        out.append(np.ascontiguousarray((127 + 100 * np.stack(channels, -1)).astype(np.uint8)))
    return out


@pytest.fixture(scope="module")
def inferred(trained, tmp_path_factory):
    import cv2

    clips = tmp_path_factory.mktemp("clips")
    write_clip(clips / "long.mp4", moving_frames(40, 96, 64))  # 40 = 4 windows of 9 + a tail
    write_clip(clips / "short.mp4", moving_frames(5, 80, 64, seed=1))  # shorter than one window
    (clips / "short.json").write_text(json.dumps({"fx": 70.0, "fy": 90.0, "cx": 30.0, "cy": 40.0}))
    portrait = clips / "portrait"
    portrait.mkdir()
    for i, f in enumerate(moving_frames(9, 48, 80, seed=2)):
        cv2.imwrite(str(portrait / f"{i:03d}.png"), f)
    (clips / "broken.mp4").write_bytes(b"not a video at all")
    mixed = clips / "mixed"
    mixed.mkdir()
    cv2.imwrite(str(mixed / "000.png"), moving_frames(1, 48, 80)[0])
    cv2.imwrite(str(mixed / "001.png"), moving_frames(1, 64, 80)[0])
    out = tmp_path_factory.mktemp("out")
    result = run_cli(
        "run", "stage=infer", f"infer.inputs=[{clips}]", f"infer.output={out}", f"paths.root={trained}", *SMALL
    )
    return clips, out, result


def test_infer_predicts_every_frame_of_every_video(inferred):
    clips, out, result = inferred
    assert result.returncode == 1, result.stdout + result.stderr[-3000:]  # two bad inputs, the rest complete
    assert "broken: " in result.stderr and "cannot be opened as a video" in result.stderr
    assert "mixed: " in result.stderr and "all frames of a folder must share one size" in result.stderr
    hands = pq.read_table(out / "long" / "hands.parquet")
    frames = hands.column("frame").to_pylist()
    assert sorted(frames) == sorted(list(range(40)) * 2)  # every frame, both slots, once
    assert hands.column("side").to_pylist()[:2] == ["left", "right"]
    times = np.asarray(hands.column("time_s"))[::2]
    assert np.allclose(times, np.arange(40) / 20.0, atol=1e-3)  # container timestamps at 20 fps
    meta = json.loads(hands.schema.metadata[b"vidihand"])
    assert meta["windows"] == [[0, 0, 9], [9, 9, 18], [18, 18, 27], [27, 27, 36], [31, 36, 40]]
    assert meta["intrinsics_source"] == "default" and meta["width"] == 96 and meta["fps"] == pytest.approx(20.0)
    summary = json.loads((out / "long" / "summary.json").read_text())
    assert summary["frames"] == 40 and summary["windows"] == 5 and set(summary["hand_fraction"]) == {"left", "right"}
    assert set(summary["seconds"]) >= {"read", "features", "decoder", "assembly"}
    portrait = pq.read_table(out / "portrait" / "hands.parquet")  # a 3-wide grid the decoder never saw
    assert sorted(portrait.column("frame").to_pylist()) == sorted(list(range(9)) * 2)
    assert np.isfinite(np.asarray(portrait.column("transl").combine_chunks().flatten())).all()


def test_short_video_is_padded_and_sidecar_intrinsics_give_joints2d(inferred):
    _, out, _ = inferred
    hands = pq.read_table(out / "short" / "hands.parquet")
    assert hands.column("frame").to_pylist() == [0, 0, 1, 1, 2, 2, 3, 3, 4, 4]  # padded frames dropped
    meta = json.loads(hands.schema.metadata[b"vidihand"])
    assert meta["intrinsics_source"] == "sidecar" and meta["intrinsics"] == {
        "fx": 70.0,
        "fy": 90.0,
        "cx": 30.0,
        "cy": 40.0,
    }
    joints = tables.hand_array(hands, "joints3d")
    uv = np.asarray(hands.column("joints2d").combine_chunks().flatten()).reshape(-1, 21, 2)
    expected = np.stack(
        [70.0 * joints[..., 0] / joints[..., 2] + 30.0, 90.0 * joints[..., 1] / joints[..., 2] + 40.0], -1
    )
    assert np.abs(uv - expected).max() <= 0.5
    transl = np.asarray(hands.column("transl").combine_chunks().flatten()).reshape(-1, 3)
    assert np.allclose(transl, joints[:, 0], atol=1e-6)
    go = torch.from_numpy(tables.hand_array(hands, "global_orient"))
    aa = torch.from_numpy(np.array(hands.column("global_orient_aa").combine_chunks().flatten()).reshape(-1, 3))
    assert torch.allclose(axis_angle_to_matrix(aa.double()), go, atol=1e-4)
    summary = json.loads((out / "short" / "summary.json").read_text())
    assert summary["frames"] == 5 and summary["windows"] == 1 and summary["padded_frames"] == 4


def read_video(path):
    import cv2

    capture = cv2.VideoCapture(str(path))
    fps, frames = capture.get(cv2.CAP_PROP_FPS), []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame.astype(np.int16))
    capture.release()
    return fps, np.stack(frames)


def test_overlay_draws_the_hands_over_the_original_frames(inferred):
    clips, out, _ = inferred
    fps, overlay = read_video(out / "long" / "overlay.mp4")
    _, original = read_video(clips / "long.mp4")
    assert overlay.shape == original.shape == (40, 64, 96, 3) and fps == pytest.approx(20.0)
    hands = pq.read_table(out / "long" / "hands.parquet")
    meta = json.loads(hands.schema.metadata[b"vidihand"])
    k = meta["intrinsics"]
    score = np.asarray(hands.column("score"))
    frame = np.asarray(hands.column("frame"))
    points = np.concatenate([tables.hand_array(hands, "vertices"), tables.hand_array(hands, "joints3d")], axis=1)
    near = np.zeros(original.shape[:3], bool)  # the projected hands' boxes, 3 px margin
    for i in np.flatnonzero(score > 0.5):
        p = points[i][points[i][:, 2] > 0.01]
        u, v = k["fx"] * p[:, 0] / p[:, 2] + k["cx"], k["fy"] * p[:, 1] / p[:, 2] + k["cy"]
        u0, u1 = int(np.clip(np.floor(u.min()) - 3, 0, 96)), int(np.clip(np.ceil(u.max()) + 3, 0, 96))
        v0, v1 = int(np.clip(np.floor(v.min()) - 3, 0, 64)), int(np.clip(np.ceil(v.max()) + 3, 0, 64))
        near[frame[i], v0:v1, u0:u1] = True
    diff = np.abs(overlay - original).max(axis=-1)
    assert near.any(), "the tiny model's hands should land in the frame"
    assert diff[~near].mean() < 4.0  # away from the hands: the input, up to re-encoding
    assert diff[near].mean() > 3 * diff[~near].mean()
    summary = json.loads((out / "long" / "summary.json").read_text())
    assert summary["overlay_codec"] in ("h264", "mpeg4") and "overlay" in summary["seconds"]


def test_infer_rerun_skips_and_another_bundle_is_refused(trained, inferred, tmp_path):
    clips, out, _ = inferred
    before = (out / "long" / "hands.parquet").read_bytes()
    again = run_cli(
        "run",
        "stage=infer",
        f"infer.inputs=[{clips / 'long.mp4'}]",
        f"infer.output={out}",
        f"paths.root={trained}",
        *SMALL,
    )
    assert again.returncode == 0 and "1 already done" in again.stdout, again.stderr[-2000:]
    assert (out / "long" / "hands.parquet").read_bytes() == before
    # Killed after its windows, before the table: the rerun reuses the windows, same bytes
    (out / "long" / "hands.parquet").unlink()
    art.remove_done(out, "long")  # its completion record (records are batched: cache_schema/records.py)
    resumed = run_cli(
        "run",
        "stage=infer",
        f"infer.inputs=[{clips / 'long.mp4'}]",
        f"infer.output={out}",
        f"paths.root={trained}",
        *SMALL,
    )
    assert resumed.returncode == 0 and (out / "long" / "hands.parquet").read_bytes() == before
    other = tmp_path / "model"
    shutil.copytree(trained / "model", other)
    bundle = json.loads((other / "bundle.json").read_text())
    bundle["training"]["steps"] = 999
    (other / "bundle.json").write_text(json.dumps(bundle))
    refused = run_cli(
        "run",
        "stage=infer",
        f"infer.inputs=[{clips / 'long.mp4'}]",
        f"infer.output={out}",
        f"infer.model={other}",
        f"paths.root={trained}",
        *SMALL,
    )
    assert refused.returncode == 2 and "provenance" in refused.stderr
    (other / "decoder.safetensors").unlink()
    missing = run_cli(
        "run",
        "stage=infer",
        f"infer.inputs=[{clips / 'long.mp4'}]",
        f"infer.model={other}",
        f"paths.root={trained}",
        *SMALL,
    )
    assert missing.returncode == 2 and "decoder.safetensors is missing" in missing.stderr
    shutil.copytree(trained / "model", tmp_path / "model2")
    wrong = run_cli(
        "run",
        "stage=infer",
        f"infer.inputs=[{clips / 'long.mp4'}]",
        f"infer.model={tmp_path / 'model2'}",
        f"infer.output={tmp_path / 'o2'}",
        f"paths.root={trained}",
        "backbone.seed=1",
        *SMALL,
    )
    assert wrong.returncode == 2 and "was made for backbone" in wrong.stderr, wrong.stderr[-2000:]


def test_streaming_equals_extract_then_predict(trained, tmp_path):
    """The features infer streams for a window equal those `extract` caches for the same segment
    (same preprocessing, prompt, sampler and per-segment noise seed), and so do the predictions."""
    from safetensors.torch import load_file

    from cache_schema import features as feat
    from cache_schema import segments as seg
    from vidihand.decoder import DecoderConfig, HandDecoder
    from vidihand.hands.mano import load_hand_models

    write_clip(tmp_path / "clip.mp4", moving_frames(9, 96, 64, seed=3))
    cached = tmp_path / "cached"
    video = [
        "dataset=video",
        f"dataset.kwargs.inputs=[{tmp_path / 'clip.mp4'}]",
        "dataset.kwargs.hfov_deg=70",
        "dataset.segment.num_frames=9",
        "dataset.preprocess.height=64",
        "extract.sampler.num_steps=3",
        "extract.taps=[L15_s2]",
        "finetune.enabled=false",
        f"paths.root={cached}",
    ]
    for stage in ("decode", "extract"):
        result = run_cli("run", f"stage={stage}", *video)
        assert result.returncode == 0, stage + result.stderr[-3000:]
    out = tmp_path / "out"
    streamed = run_cli(
        "run",
        "stage=infer",
        f"infer.inputs=[{tmp_path / 'clip.mp4'}]",
        f"infer.output={out}",
        "infer.keep_features=true",
        "infer.overlay=false",
        f"paths.root={trained}",
        *SMALL,
    )
    assert streamed.returncode == 0, streamed.stderr[-3000:]
    assert not (out / "clip" / "overlay.mp4").exists()
    cache = feat.FeatureCache(cached / "features")
    ((sid, (grid, row)),) = seg.SegmentStore(cached / "segments").index().items()
    assert sid == "video/clip/000000"
    stored = cache.read(feat.grid_name(3, 4, 6), "L15_s2", row)
    kept = np.load(out / "clip" / "windows" / "0000000.features.npy")
    assert kept.dtype == stored.dtype and np.array_equal(kept, stored)

    bundle = json.loads((trained / "model" / "bundle.json").read_text())
    decoder = HandDecoder(DecoderConfig.from_dict(bundle["decoder"]), load_hand_models(trained / "hand_model"))
    decoder.load_state_dict(load_file(str(trained / "model" / "decoder.safetensors")))
    cam = tables.read_cameras(cached / "segments" / "cameras.parquet").to_pylist()[0]
    k = torch.tensor([[cam["fx"], cam["fy"], cam["cx"], cam["cy"]]], dtype=torch.float32)
    size = torch.tensor([[cam["width"], cam["height"]]], dtype=torch.float32)
    with torch.no_grad():
        pred = decoder.eval()(torch.from_numpy(stored.astype(np.float32))[None], k, 9, image_size=size)
    hands = pq.read_table(out / "clip" / "hands.parquet")
    joints = tables.hand_array(hands, "joints3d").reshape(9, 2, 21, 3)
    assert np.allclose(joints, pred.joints3d[0].double().numpy(), atol=1e-5)
    score = np.asarray(hands.column("score")).reshape(9, 2)
    assert np.allclose(score, torch.sigmoid(pred.vis_logit[0]).numpy(), atol=1e-6)
