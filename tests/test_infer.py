"""The trained-model bundle (`export`) and inference on the user's videos (`infer`), through the CLI
on a small synthetic run (tiny backbone, tiny decoder trained for a few steps)."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from fractions import Fraction
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from helpers import run_cli, with_overrides
from trees import TREE, copy_tree

from cache_schema import artifact as art
from cache_schema import tables
from vidihand.hands.geometry import axis_angle_to_matrix
from vidihand.sources.base import SourceError

# The session's decode→extract tree (tests/trees.py), its L15_s2 decoder trained for 2 steps.
SMALL = with_overrides(TREE, "decoder.train.steps=2")


@pytest.fixture(scope="module")
def trained(extracted_tree, tmp_path_factory):
    root = copy_tree(extracted_tree, tmp_path_factory.mktemp("infer"))
    # train_decoder on the copy (stage=all finds decode and extract complete; finetune.enabled=false
    # skips render and encode), then export alone: stage=all would predict and evaluate in between.
    for stages in (["stage=all", "stop_after=train_decoder"], ["stage=export"]):
        result = run_cli("run", *stages, f"paths.root={root}", *SMALL)
        assert result.returncode == 0, " ".join(stages) + result.stdout + result.stderr[-3000:]
    return root


def test_export_writes_a_self_describing_bundle(trained):
    model = trained / "model" / "L15_s2"  # one bundle per tap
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


def test_one_bundle_per_tap_and_older_bundles_still_load(tmp_path):
    """A sweep over decoder.tap exports one bundle per tap (model/{tap}/), so the second job's
    export does not collide with the first's; a v1 bundle (model/ itself) still loads."""
    from pipeline.config import load_config
    from pipeline.context import RunContext
    from pipeline.stage import PipelineError
    from stages.infer import bundle_folder, load_bundle

    folders = {
        tap: bundle_folder(RunContext(load_config([f"paths.root={tmp_path}", f"decoder.tap={tap}"])))
        for tap in ("L14_s7", "L15_s7")
    }
    assert folders == {tap: tmp_path / "model" / tap for tap in folders}
    chosen = load_config([f"paths.root={tmp_path}", f"infer.model={tmp_path / 'elsewhere'}"])
    assert bundle_folder(RunContext(chosen)) == tmp_path / "elsewhere"
    old = tmp_path / "model"
    (old / "decoder.safetensors").parent.mkdir(parents=True, exist_ok=True)
    (old / "decoder.safetensors").write_bytes(b"weights")
    files = {"decoder.safetensors": art.file_sha256(old / "decoder.safetensors")}
    (old / "bundle.json").write_text(json.dumps({"schema": "model_bundle", "version": 1, "files": files}))
    assert load_bundle(old)["version"] == 1
    with pytest.raises(PipelineError, match=r"exported before bundles went per tap: infer.model=.*/model\)"):
        load_bundle(folders["L15_s7"])
    (old / "bundle.json").write_text(json.dumps({"schema": "model_bundle", "version": 3, "files": files}))
    with pytest.raises(PipelineError, match="this code reads model_bundle v1/v2; export the bundle again"):
        load_bundle(old)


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


def test_frame_progress_counts_the_frames_of_finished_windows(tmp_path):
    from stages.infer import FrameProgress

    progress = FrameProgress(tmp_path, {"a": 40, "b": 5, "broken": 0}, 9)
    assert progress.total == 45 and progress.poll() == 0
    windows = tmp_path / "a" / "windows"
    windows.mkdir(parents=True)
    (windows / "0000000.parquet").write_bytes(b"")
    (windows / "0000000.features.npy").write_bytes(b"")  # kept features are not windows
    assert progress.poll() == 9
    for start in (9, 18, 27, 31):  # the last window keeps 4 frames (36..39)
        (windows / f"{start:07d}.parquet").write_bytes(b"")
    (tmp_path / "b" / "windows").mkdir(parents=True)
    (tmp_path / "b" / "windows" / "0000000.parquet").write_bytes(b"")
    assert progress.poll() == 45 and progress.complete == {"a", "b"}
    # With chunk records, a finished video counts the source frames its chunks own (here 7 of a
    # header's 8: the rest were interpolated, the windows count model frames).
    progress = FrameProgress(tmp_path, {"c": 8}, 9, {"c": [0]})
    (tmp_path / "c" / "windows").mkdir(parents=True)
    (tmp_path / "c" / "windows" / "0000000.parquet").write_bytes(b"")
    assert progress.poll() == 8 and not progress.complete  # a window: its planned frames, the chunk not done
    (tmp_path / "c" / "chunks").mkdir()
    (tmp_path / "c" / "chunks" / "0000000.json").write_text(json.dumps({"source": list(range(7))}))
    assert progress.poll() == 7 and progress.complete == {"c"}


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


def write_clip(path, frames, fps=20.0, times=None, rotation=0):
    """An H.264 mp4 of RGB `frames` written with PyAV: at `fps`, or at `times` (seconds, any
    spacing: a variable frame rate) on a 1/1000 s grid; `rotation` sets the display matrix
    (counter-clockwise degrees, as a phone writes it)."""
    import av

    base = Fraction(1, 1000)
    times = np.arange(len(frames)) / fps if times is None else np.asarray(times)
    container = av.open(str(path), "w")
    stream = container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1000))
    stream.height, stream.width = frames[0].shape[:2]
    stream.pix_fmt, stream.time_base, stream.codec_context.time_base = "yuv420p", base, base
    stream.codec_context.options = {"crf": "10"}
    if rotation:
        stream.set_display_rotation(rotation)
    for frame, t in zip(frames, times):
        out = av.VideoFrame.from_ndarray(frame, format="rgb24")
        out.pts, out.time_base = int(round(t / base)), base
        for packet in stream.encode(out):
            container.mux(packet)
    for packet in stream.encode():
        container.mux(packet)
    container.close()


def write_audio_only(path):
    """An mp4 holding one AAC stream and no video."""
    import av

    container = av.open(str(path), "w")
    stream = container.add_stream("aac", rate=16000)
    for i in range(8):
        frame = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
        frame.sample_rate, frame.pts = 16000, i * 1024
        for packet in stream.encode(frame):
            container.mux(packet)
    for packet in stream.encode():
        container.mux(packet)
    container.close()


def read_video(path):
    """What a player sees: codec, pixel format, average rate, frame times (from the first) and RGB frames."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        info = {"codec": stream.codec_context.name, "pix_fmt": stream.codec_context.pix_fmt}
        info["fps"], info["rotation"] = float(stream.average_rate), []
        frames, times = [], []
        for frame in container.decode(stream):
            frames.append(frame.to_ndarray(format="rgb24").astype(np.int16))
            times.append(float(frame.time))
            info["rotation"].append(frame.rotation)
    return info, np.asarray(times) - times[0], np.stack(frames)


def test_a_camera_card_folder_lists_its_videos_and_skips_the_rest(tmp_path):
    """A GoPro card: each MP4 an input; thumbnails, proxies of videos that are there, notes, stray
    JSON and hidden files skipped with their reason; a sidecar is neither; a named file is an input."""
    import cv2

    from vidihand.sources.listing import list_inputs

    card = tmp_path / "100GOPRO"
    card.mkdir()
    for name in ("GX010001.MP4", "GH010002.MP4", "GOPR0003.MP4", "broken.mp4"):
        (card / name).write_bytes(b"unread here")
    for name in ("GX010001.THM", "GL010001.LRV", "GL010002.LRV", "GOPR0003.LRV", "GL010004.LRV", "notes.txt"):
        (card / name).write_bytes(b"x")
    (card / "GX010001.json").write_text("{}")  # the sidecar of GX010001.MP4
    (card / "settings.json").write_text("{}")
    (card / ".DS_Store").write_bytes(b"x")
    (card / "MISC").mkdir()
    (card / "frames").mkdir()
    cv2.imwrite(str(card / "frames" / "000.png"), np.zeros((4, 4, 3), np.uint8))
    (card / "frames.json").write_text("{}")  # a frame folder's sidecar by stem: not listed either
    found, skipped = list_inputs([str(card), str(tmp_path / "named.txt")])
    names = ["GH010002.MP4", "GOPR0003.MP4", "GX010001.MP4", "broken.mp4", "frames", "named.txt"]
    assert [p.name for p in found] == names
    reasons = {e.path.name: e.reason for e in skipped}
    assert reasons == {
        ".DS_Store": "hidden",
        "GL010001.LRV": "the low-resolution proxy of GX010001.MP4",
        "GL010002.LRV": "the low-resolution proxy of GH010002.MP4",
        "GOPR0003.LRV": "the low-resolution proxy of GOPR0003.MP4",
        "GL010004.LRV": "a low-resolution proxy without its full video here; rename it to .mp4 to use it",
        "GX010001.THM": "a camera's thumbnail",
        "MISC": "a folder without .jpeg/.jpg/.png frames",
        "notes.txt": "not a video (.txt)",
        "settings.json": "a .json that is no video's intrinsics sidecar",
    }


def test_bad_inputs_are_named(tmp_path):
    from vidihand.inference import read_input

    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(SourceError, match="notes.txt: unsupported extension"):
        read_input(tmp_path / "notes.txt")
    write_clip(tmp_path / "whole.mp4", moving_frames(30, 64, 48))
    blob = (tmp_path / "whole.mp4").read_bytes()
    (tmp_path / "cut.mp4").write_bytes(blob[: len(blob) // 2])  # a real mp4 cut in half
    with pytest.raises(SourceError, match="cut.mp4: cannot be opened as a video"):
        read_input(tmp_path / "cut.mp4")
    write_audio_only(tmp_path / "voice.mp4")
    with pytest.raises(SourceError, match=r"voice.mp4: has no video stream \(an audio-only container\? streams: audio"):
        read_input(tmp_path / "voice.mp4")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SourceError, match="empty: a folder without"):
        read_input(tmp_path / "empty")
    with pytest.raises(SourceError, match="gone.mp4: no such file"):
        read_input(tmp_path / "gone.mp4")


def test_container_timestamps_and_rotation_are_honoured(tmp_path):
    """A variable-frame-rate clip keeps its timestamps; a clip whose display matrix says 90 degrees
    comes out turned (upright), in `infer` and in `dataset=video` alike (one decoder)."""
    from vidihand.inference import read_input
    from vidihand.sources.video import VideoSource, probe_header

    times = [0.0, 0.04, 0.1, 0.11, 0.3, 0.31, 0.32, 0.5, 0.7, 0.75]
    frames = moving_frames(10, 64, 48)
    write_clip(tmp_path / "vfr.mp4", frames, times=times)
    clip = read_input(tmp_path / "vfr.mp4")
    assert np.allclose(clip.times, times, atol=1e-6) and clip.variable_rate and clip.rotation == 0
    _, coded_times, _ = read_video(tmp_path / "vfr.mp4")
    assert np.array_equal(clip.times, coded_times)  # exactly the container's pts
    for rotation, turns in ((90, 1), (-90, 3), (180, 2)):
        write_clip(tmp_path / "phone.mp4", frames, rotation=rotation)
        header = probe_header(tmp_path / "phone.mp4", "re-encode it")
        clip = read_input(tmp_path / "phone.mp4")
        upright = np.rot90(np.stack(frames), turns, axes=(1, 2))
        assert header.rotation == clip.rotation == turns and clip.frames.shape == upright.shape
        assert (header.width, header.height) == (upright.shape[2], upright.shape[1])
        error = np.abs(clip.frames.astype(int) - upright).mean()  # the written frames, turned (4:2:0 chroma loss)
        wrong = np.abs(clip.frames.astype(int) - np.rot90(np.stack(frames), turns + 2, axes=(1, 2))).mean()
        assert error < 4.0 and wrong > 5 * error, (error, wrong)
        assert np.allclose(clip.times, np.arange(10) / 20.0) and not clip.variable_rate
        source = VideoSource([str(tmp_path / "phone.mp4")], hfov_deg=70)
        (info,) = source.sequences()
        assert (info.width, info.height, info.num_frames) == (header.width, header.height, 10)
        assert np.array_equal(np.stack(list(source.read_frames(info))), clip.frames)


def moving_frames(n, w, h, seed=0):
    """A smooth pattern drifting right (smooth, so that lossy codecs change it little)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    out = []
    for i in range(n):
        phase = 2 * np.pi * (x + 2 * i) / w
        channels = [np.sin(phase + c + seed) * np.cos(2 * np.pi * y / h + c) for c in (0.0, 2.0, 4.0)]
        out.append(np.ascontiguousarray((127 + 100 * np.stack(channels, -1)).astype(np.uint8)))
    return out


SHORT_Q = (0.0, np.sin(0.3), 0.0, np.cos(0.3))  # camera-to-world: 0.6 rad about y (x y z w)


@pytest.fixture(scope="module")
def inferred(trained, tmp_path_factory):
    import cv2

    clips = tmp_path_factory.mktemp("clips")
    write_clip(clips / "long.mp4", moving_frames(40, 96, 64))  # 40 = 4 windows of 9 + a tail
    write_clip(clips / "short.mp4", moving_frames(5, 80, 64, seed=1))  # shorter than one window
    (clips / "short.json").write_text(json.dumps({"fx": 70.0, "fy": 90.0, "cx": 30.0, "cy": 40.0}))
    # short's camera trajectory (TUM), poses for its first 3 frames (0, 0.05, 0.1 s) only
    (clips / "short.tum").write_text(
        "".join(
            f"{t} {0.1 + t} -0.2 {3 * t} {SHORT_Q[0]} {SHORT_Q[1]} {SHORT_Q[2]} {SHORT_Q[3]}\n"
            for t in (0.0, 0.05, 0.1)
        )
    )
    portrait = clips / "portrait"
    portrait.mkdir()
    for i, f in enumerate(moving_frames(9, 48, 80, seed=2)):
        cv2.imwrite(str(portrait / f"{i:03d}.png"), f)
    (clips / "broken.mp4").write_bytes(b"not a video at all")
    vfr = [0.0, 0.05, 0.08, 0.2, 0.21, 0.22, 0.4, 0.45, 0.5, 0.52, 0.7]  # 11 frames, uneven
    write_clip(clips / "vfr.mp4", moving_frames(11, 64, 48, seed=4), times=vfr)
    write_clip(clips / "phone.mp4", moving_frames(9, 96, 64, seed=5), rotation=-90)  # shown as 64 wide, 96 high
    write_audio_only(clips / "voice.mp4")
    write_clip(clips / "whole.mp4", moving_frames(30, 64, 48))
    blob = (clips / "whole.mp4").read_bytes()
    (clips / "cut.mp4").write_bytes(blob[: len(blob) // 2])
    (clips / "whole.mp4").unlink()
    # what a camera's card holds besides its videos: listed in skipped.json, never failed
    (clips / "long.THM").write_bytes(b"\xff\xd8\xff\xe0 a thumbnail")
    (clips / "GL010009.LRV").write_bytes(b"a proxy whose GX010009.MP4 is not here")
    (clips / "notes.txt").write_text("take 3: both hands")
    (clips / "._long.mp4").write_bytes(b"macOS resource fork")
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
    assert "voice: " in result.stderr and "has no video stream (an audio-only container?" in result.stderr
    assert "cut: " in result.stderr and "cut.mp4: cannot be opened as a video" in result.stderr
    done = set(art.list_done(out))
    assert done == {"long", "short", "portrait", "vfr", "phone"}
    skipped = {Path(e["path"]).name: e["reason"] for e in json.loads((out / "skipped.json").read_text())}
    assert set(skipped) == {"long.THM", "GL010009.LRV", "notes.txt", "._long.mp4"}, skipped  # not short.json
    assert "without its full video" in skipped["GL010009.LRV"] and skipped["._long.mp4"] == "hidden"
    assert "skipped 4 entries" in result.stdout and f"{clips / 'notes.txt'}: not a video (.txt)" in result.stdout
    assert not any(name in result.stderr for name in ("THM", "LRV", "notes"))
    # One bar over the frames of every input (headers: 40 + 5 + 9 + 11 + 9 + the 2 of `mixed`), with
    # an ETA; the frames of the videos that completed are counted.
    rate = r"[\d.?]+ *(?:frame/s|s/frame)"
    bars = re.findall(r"infer: +\d+%\|[^|]*\| (\d+)/(\d+) \[[\d:]+<[\d:?]+, +" + rate, result.stderr)
    assert bars and bars[-1] == ("74", "76"), result.stderr[-2000:]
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
    assert set(summary["seconds"]) >= {"read", "vace_context", "sampling", "decoder", "assembly"}
    portrait = pq.read_table(out / "portrait" / "hands.parquet")  # a 3-wide grid the decoder never saw
    assert sorted(portrait.column("frame").to_pylist()) == sorted(list(range(9)) * 2)
    assert np.isfinite(np.asarray(portrait.column("transl").combine_chunks().flatten())).all()
    vfr = pq.read_table(out / "vfr" / "hands.parquet")
    assert np.allclose(np.asarray(vfr.column("time_s"))[::2], read_video(clips / "vfr.mp4")[1], atol=1e-9)
    assert json.loads(vfr.schema.metadata[b"vidihand"])["variable_frame_rate"] is True
    phone = json.loads(pq.read_table(out / "phone" / "hands.parquet").schema.metadata[b"vidihand"])
    assert (phone["width"], phone["height"], phone["rotation_deg"]) == (64, 96, 270)  # upright, as displayed
    assert (phone["intrinsics"]["cx"], phone["intrinsics"]["cy"]) == (32.0, 48.0)  # K of the upright frames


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
    # short.tum beside it: the world frame, poses for frames 0-2; frames 3-4 (after the last pose) flagged
    world = summary["world"]
    assert world["path"].endswith("short.tum") and world["format"] == "tum" and world["frames_with_pose"] == 3
    assert world["frames_without_pose"] == [[3, 4]] and meta["world"] == world
    assert hands.column("world_valid").to_pylist() == [True] * 6 + [False] * 4
    R = np.array([[np.cos(0.6), 0, np.sin(0.6)], [0, 1, 0], [-np.sin(0.6), 0, np.cos(0.6)]])
    t = np.array([[0.1 + s, -0.2, 3 * s] for s in (0.0, 0.05, 0.1)]).repeat(2, axis=0)
    world_joints = np.array(hands.column("joints3d_world").to_pylist()[:6]).reshape(6, 21, 3)
    np.testing.assert_allclose(world_joints, joints[:6] @ R.T + t[:, None], atol=1e-5)
    assert hands.column("joints3d_world").to_pylist()[6:] == [None] * 4
    assert "world" not in json.loads((out / "long" / "summary.json").read_text())  # no trajectory: camera frame only


def test_joints2d_of_a_joint_at_or_behind_the_camera_is_nan():
    """infer's joints2d rows: the pinhole formula in front of the camera, NaN at z <= 0 (it has no
    pixel; dividing by z would give inf at z = 0 and a pixel mirrored through (cx, cy) behind)."""
    from vidihand.inference import assemble_rows
    from vidihand.sources.base import Intrinsics

    joints = np.tile(np.array([0.1, -0.05, 0.4]), (2, 21, 1)) + np.linspace(0, 0.02, 21)[None, :, None]
    joints[1, 3, 2], joints[1, 4, 2] = 0.0, -0.3  # the right hand's thumb tip at and behind the camera
    rot = np.eye(3)
    hands = tables.hands_table(
        segment_id=["clip", "clip"],
        frame=[0, 0],
        side=["left", "right"],
        joints3d=list(joints),
        global_orient=[rot, rot],
        hand_pose=[np.tile(rot, (15, 1, 1))] * 2,
        betas=[np.zeros(10)] * 2,
    )
    out = assemble_rows(hands, np.array([0.0]), Intrinsics(70.0, 90.0, 30.0, 40.0))
    uv = np.asarray(out.column("joints2d").combine_chunks().flatten()).reshape(2, 21, 2)
    j = tables.hand_array(hands, "joints3d")  # the stored float32 joints
    with np.errstate(divide="ignore"):  # the reference divides by the z = 0 joint too; only the others are compared
        expected = np.stack([70.0 * j[..., 0] / j[..., 2] + 30.0, 90.0 * j[..., 1] / j[..., 2] + 40.0], -1)
    behind = np.zeros((2, 21), bool)
    behind[1, 3:5] = True
    assert np.isnan(uv[behind]).all()
    np.testing.assert_allclose(uv[~behind], expected[~behind].astype(np.float32), rtol=1e-6)


def test_overlay_draws_the_hands_over_the_original_frames(inferred):
    clips, out, _ = inferred
    info, times, overlay = read_video(out / "long" / "overlay.mp4")
    source_info, source_times, original = read_video(clips / "long.mp4")
    assert (info["codec"], info["pix_fmt"]) == ("h264", "yuv420p")  # what browsers play
    assert overlay.shape == original.shape == (40, 64, 96, 3) and info["fps"] == source_info["fps"] == 20.0
    assert np.allclose(times, source_times, atol=1e-4)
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
    assert summary["overlay_codec"] == "h264" and summary["overlay_size"] == [96, 64]
    assert {"overlay_render", "overlay_encode"} <= set(summary["seconds"])
    # A variable frame rate stays variable; a rotated phone clip is drawn upright.
    info, times, _ = read_video(out / "vfr" / "overlay.mp4")
    assert np.allclose(times, read_video(clips / "vfr.mp4")[1], atol=1e-4) and len(times) == 11
    info, _, phone = read_video(out / "phone" / "overlay.mp4")
    assert phone.shape == (9, 96, 64, 3) and set(info["rotation"]) == {0}


def test_infer_draws_qualitative_panels_spread_over_each_video(inferred):
    """`infer.qualitative.count=4` (the default): from each quarter of the video, the frame with the
    most hands above the threshold; one PNG each and a contact sheet, listed in summary.json."""
    from matplotlib.image import imread

    _, out, _ = inferred
    summary = json.loads((out / "long" / "summary.json").read_text())
    q = summary["qualitative"]
    hands = pq.read_table(out / "long" / "hands.parquet")
    present = np.bincount(np.asarray(hands.column("frame"))[np.asarray(hands.column("score")) > 0.5], minlength=40)
    assert len(q["frames"]) == 4
    for k, f in enumerate(q["frames"]):  # 40 frames: stretches 0-9, 10-19, 20-29, 30-39
        assert 10 * k <= f < 10 * (k + 1) and present[f] == present[10 * k : 10 * (k + 1)].max()
    assert q["files"] == [f"qualitative/{k + 1:02d}_long_f{f:05d}.png" for k, f in enumerate(q["frames"])]
    image = imread(out / "long" / q["files"][0])
    assert image.shape[0] > 5 * 240 and image.shape[1] > 240 * 96 / 64  # five rows of 240 px, one column
    assert (out / "long" / q["contact_sheet"]).is_file()


def test_infer_records_a_finished_video_in_3d(trained, inferred, tmp_path):
    """`infer.recording=true`: the worker's last step (`stages.infer._look`) run in process on the
    fixture's `long` video; the .rrd read back with rerun's own reader has every frame on the timeline
    at its time, our meshes, and the pinhole of the intrinsics used. A finished video whose record
    lacks the recording (or has other panels) is not fresh: a rerun redoes it from its windows."""
    pytest.importorskip("rerun", reason="the recording needs the rerun-sdk (pip install 'vidihand[viewer]')")
    from types import SimpleNamespace

    from rerun.chunk import RrdReader

    from stages.infer import InferStage, _look, _looked
    from vidihand.hands.mano import load_hand_models
    from vidihand.inference import read_input
    from vidihand.sources.base import Intrinsics

    clips, out, _ = inferred
    hands = pq.read_table(out / "long" / "hands.parquet")
    meta = json.loads(hands.schema.metadata[b"vidihand"])
    k = meta["intrinsics"]
    faces = {side: m.faces for side, m in load_hand_models(trained / "hand_model").items()}
    looking = {"count": 0, "frames": [], "cell_height": 240, "recording": True}
    body = _look(
        {"faces": faces, "bundle_sha256": meta["bundle_sha256"]},
        {"looking": looking, "score_threshold": 0.5},
        "long",
        read_input(clips / "long.mp4"),
        hands,
        Intrinsics(k["fx"], k["fy"], k["cx"], k["cy"]),
        tmp_path,
        {},
    )
    assert body["recording"]["file"] == "recording.rrd" and body["recording"]["frames"] == 40
    stage, without = InferStage(), dict(looking, recording=False)
    wants = SimpleNamespace(data={"looking": looking, "formats": ["parquet"]})
    assert not stage.fresh(wants, None, {"info": {"looked": _looked(without)}})  # redone, to add it
    assert not stage.fresh(wants, None, {"info": {"frames": 40}})  # a record from before panels existed
    assert stage.fresh(wants, None, {"info": {"looked": _looked(looking)}})
    assert stage.fresh(
        SimpleNamespace(data={"looking": without, "formats": ["parquet"]}), None, {"info": {"looked": _looked(looking)}}
    )
    batches: dict[str, list] = {}
    for chunk in RrdReader(tmp_path / "recording.rrd").stream().to_chunks():
        batches.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())

    def column(entity, name):
        return [v for b in batches[entity] if name in b.schema.names for v in b.column(name).to_pylist()]

    image = "/world/camera/image"
    assert sorted(column(image, "frame")) == list(range(40)) and len(column(image, "EncodedImage:blob")) == 40
    times = sorted(t.total_seconds() for t in column(image, "time"))  # a duration timeline: the frames' times
    assert np.allclose(times, np.arange(40) / 20.0, atol=1e-3)
    k = meta["intrinsics"]
    (pinhole,) = column("/world/camera", "Pinhole:image_from_camera")  # column-major 3x3, float32
    assert pinhole[0] == pytest.approx([k["fx"], 0.0, 0.0, 0.0, k["fy"], 0.0, k["cx"], k["cy"], 1.0], rel=1e-6)
    assert column("/world/camera", "Pinhole:resolution") == [[[96.0, 64.0]]]
    ours = [e for e in batches if e.startswith("/world/hands/") and e.endswith("/mesh")]
    assert ours and all(e.startswith("/world/hands/ViDiHand\\ \\(ours\\)/") for e in ours)
    verts = [v for e in ours for v in column(e, "Mesh3D:vertex_positions") if v]
    assert verts and {len(v) for v in verts} == {778}
    assert "/plots/score/ViDiHand\\ \\(ours\\)/left" in batches


def test_infer_rerun_skips_and_another_bundle_is_refused(trained, inferred, tmp_path):
    clips, out, _ = inferred
    before = (out / "long" / "hands.parquet").read_bytes()
    # A camera card's folder: the video, its thumbnail, its proxy and notes -> exit 0, the rest listed
    card = tmp_path / "card"
    card.mkdir()
    os.link(clips / "long.mp4", card / "long.mp4")
    (card / "long.THM").write_bytes(b"\xff\xd8\xff\xe0 a thumbnail")
    (card / "long.LRV").write_bytes(b"a proxy")
    (card / "notes.txt").write_text("take 1")
    again = run_cli(
        "run",
        "stage=infer",
        f"infer.inputs=[{card}]",
        f"infer.output={out}",
        f"paths.root={trained}",
        *SMALL,
    )
    assert again.returncode == 0 and "1 already done" in again.stdout, again.stderr[-2000:]
    assert "skipped 3 entries" in again.stdout
    assert f"{card / 'long.LRV'}: the low-resolution proxy of long.mp4" in again.stdout
    assert [e["path"] for e in json.loads((out / "skipped.json").read_text())] == [
        str(card / n) for n in ("long.LRV", "long.THM", "notes.txt")
    ]
    assert (out / "long" / "hands.parquet").read_bytes() == before
    # Killed after its windows, before the table: the rerun reuses the windows, same bytes
    (out / "long" / "hands.parquet").unlink()
    art.remove_done(out, "long")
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
    shutil.copytree(trained / "model" / "L15_s2", other)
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
    shutil.copytree(trained / "model" / "L15_s2", tmp_path / "model2")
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
    (same preprocessing, prompt, sampler and per-segment noise seed), and so do the predictions.
    The clip has HOI4D's aspect (16:9; 112x64 here, 854x480 there): its 4x7 token grid is wider
    than the 4x5 the decoder was trained on (30x54 against 30x42 at real size), and it decodes
    through the `predict` stage's worker as well as through `infer`."""
    from safetensors.torch import load_file

    from cache_schema import features as feat
    from cache_schema import segments as seg
    from vidihand.decoder import DecoderConfig, HandDecoder
    from vidihand.hands.mano import load_hand_models

    write_clip(tmp_path / "clip.mp4", moving_frames(9, 112, 64, seed=3))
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
    result = run_cli("run", "stage=all", "stop_after=extract", *video)  # decode and extract, one driver
    assert result.returncode == 0, result.stderr[-3000:]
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
    ((sid, _),) = seg.SegmentStore(cached / "segments").index().items()
    assert sid == "video/clip/000000"
    (entry,) = cache.index().to_pylist()  # what `predict` plans from
    grid, row = entry["grid"], entry["row"]
    assert grid == feat.grid_name(3, 4, 7)
    assert set(feat.FeatureCache(trained / "features").index().column("grid").to_pylist()) == {feat.grid_name(3, 4, 5)}
    stored = cache.read(grid, "L15_s2", row)
    kept = np.load(out / "clip" / "windows" / "0000000.features.npy")
    assert kept.dtype == stored.dtype and np.array_equal(kept, stored)

    bundle = json.loads((trained / "model" / "L15_s2" / "bundle.json").read_text())
    decoder = HandDecoder(DecoderConfig.from_dict(bundle["decoder"]), load_hand_models(trained / "hand_model"))
    decoder.load_state_dict(load_file(str(trained / "model" / "L15_s2" / "decoder.safetensors")))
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

    # The same cache through `predict`'s worker, with the trained run's latest checkpoint.
    from stages import predict
    from vidihand.training import latest_checkpoint

    decoders = trained / "decoders" / "L15_s2"
    context = predict.setup_actor(
        {
            "checkpoint": str(latest_checkpoint(decoders)),
            "decoder": art.read_meta(decoders).provenance_inputs["decoder"],
            "hand_model": str(trained / "hand_model"),
            "num_gpus": 0,
            "torch_threads": 1,
        }
    )
    payload = {"segment_id": sid, "grid": grid, "row": row, "tap": "L15_s2", "item_id": sid}
    payload.update(root=str(tmp_path / "predictions"), features_root=str(cached / "features"))
    payload["segments_root"] = str(cached / "segments")
    assert predict.predict_item(context, payload) == {"rows": 18}
    (part,) = (tmp_path / "predictions").rglob("*.parquet")
    predicted = pq.read_table(part)
    assert predicted.column("frame").to_pylist() == [f for f in range(9) for _ in range(2)]
    assert np.allclose(tables.hand_array(predicted, "joints3d").reshape(9, 2, 21, 3), joints, atol=1e-5)
    assert np.allclose(np.asarray(predicted.column("score")).reshape(9, 2), score, atol=1e-6)


def test_kill_9_mid_video_then_rerun_gives_the_same_files(trained, inferred, tmp_path):
    """A real kill -9 of the driver after the first window's rows are on disk: the rerun resumes
    per window and writes the same bytes as the uninterrupted run (summary.json: all but the
    seconds it measured)."""
    from helpers import REPO, shared_ray_address

    clips, out, _ = inferred
    killed = tmp_path / "killed"
    args = [
        "run",
        f"ray.address={shared_ray_address()}",
        "stage=infer",
        f"infer.inputs=[{clips / 'long.mp4'}]",
        f"infer.output={killed}",
        f"paths.root={trained}",
        *SMALL,
    ]
    env = dict(os.environ, PYTHONPATH=str(REPO), RAY_DISABLE_DOCKER_CPU_WARNING="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline", *args],
        cwd=REPO,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    windows = killed / "long" / "windows"
    deadline = time.monotonic() + 600  # hang guard only
    try:
        while not (windows / "0000000.parquet").exists():
            assert proc.poll() is None, f"infer exited ({proc.returncode}) before its first window"
            assert time.monotonic() < deadline, "no window written in 600 s"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert not (killed / "long" / "hands.parquet").exists() and len(list(windows.glob("*.parquet"))) < 5
    resumed = run_cli(*args[:1], *args[2:])
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    for name in ("hands.parquet", "overlay.mp4", *(f"windows/{w.name}" for w in (out / "long" / "windows").iterdir())):
        assert (killed / "long" / name).read_bytes() == (out / "long" / name).read_bytes(), name
    summaries = [json.loads((root / "long" / "summary.json").read_text()) for root in (killed, out)]
    assert [{k: v for k, v in s.items() if k != "seconds"} for s in summaries] == [
        {k: v for k, v in summaries[1].items() if k != "seconds"}
    ] * 2


def test_chunks_on_two_actors_equal_one_actor(trained, inferred, tmp_path):
    """`long` (40 frames, 5 windows of 9) cut into 5 chunks of one window on 2 actors at once writes
    the bytes the fixture's run (1 chunk, 1 actor) wrote: hands.parquet, overlay.mp4, every window."""
    clips, out, _ = inferred
    two = tmp_path / "two"
    result = run_cli(
        "run",
        "stage=infer",
        f"infer.inputs=[{clips / 'long.mp4'}]",
        f"infer.output={two}",
        "infer.chunk_windows=1",
        "infer.num_actors=2",
        f"paths.root={trained}",
        *SMALL,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert sorted(p.name for p in (two / "long" / "chunks").iterdir()) == [f"{s:07d}.json" for s in (0, 9, 18, 27, 36)]
    for name in ("hands.parquet", "overlay.mp4", *(f"windows/{w.name}" for w in (out / "long" / "windows").iterdir())):
        assert (two / "long" / name).read_bytes() == (out / "long" / name).read_bytes(), name
    summary = json.loads((two / "long" / "summary.json").read_text())
    assert summary["chunks"] == 5 and summary["frames"] == 40


def test_the_python_api_equals_the_stage(trained, inferred):
    """`vidihand.load_model(bundle, backbone, hand_model).predict(video)` on the trained bundle gives
    the rows `stage=infer` wrote for the same video (its hands.parquet without the file metadata)."""
    import vidihand

    clips, out, _ = inferred
    model = vidihand.load_model(trained / "model" / "L15_s2", backbone="tiny", hand_model=trained / "hand_model")
    hands = model.predict(clips / "long.mp4")
    written = pq.read_table(out / "long" / "hands.parquet")
    assert hands.equals(written.replace_schema_metadata(None))
    assert hands.num_rows == 80 and np.asarray(hands.column("model_frame")).all()
    frames = np.stack(moving_frames(9, 80, 64, seed=1))
    times = np.arange(9) / 20.0
    short = model.predict(frames, times=times, intrinsics={"fx": 70.0, "fy": 90.0, "cx": 30.0, "cy": 40.0})
    assert short.column("frame").to_pylist() == [f for f in range(9) for _ in range(2)]
    assert np.allclose(np.asarray(short.column("time_s"))[::2], times)


@pytest.mark.slow
def test_infer_formats_write_motion_files_that_match_hands_parquet(trained, tmp_path_factory):
    """`infer.formats`: the motion files beside hands.parquet, exact to it; the default writes
    nothing new and the same hands.parquet."""
    import cv2
    import pygltflib as gl
    from motion_fixtures import evaluate_mesh, node_named, table_rows

    from vidihand.motion.bvh import read_bvh
    from vidihand.motion.skeleton import OPENCV_TO_YUP

    root = trained
    clips = tmp_path_factory.mktemp("clips")
    folder = clips / "walk"
    folder.mkdir()
    y, x = np.mgrid[0:64, 0:96]
    for i in range(12):
        frame = (127 + 100 * np.sin(2 * np.pi * (x + 3 * i) / 96)[..., None] * np.ones(3)).astype(np.uint8)
        cv2.imwrite(str(folder / f"{i:03d}.png"), frame + (y[..., None] % 7).astype(np.uint8))
    plain, motion = tmp_path_factory.mktemp("plain"), tmp_path_factory.mktemp("formats")
    common = ("run", "stage=infer", f"infer.inputs=[{clips}]", f"paths.root={root}", "infer.overlay=false", *SMALL)
    for out, extra in ((plain, []), (motion, ["infer.formats=[parquet,glb,bvh,npz]", "infer.score_threshold=0.0"])):
        result = run_cli(*common, f"infer.output={out}", *extra)
        assert result.returncode == 0, result.stdout + result.stderr[-3000:]

    # The default asks for nothing more: the same table, no motion files
    assert sorted(p.name for p in (plain / "walk").iterdir() if p.is_file()) == ["hands.parquet", "summary.json"]
    assert (plain / "walk" / "hands.parquet").read_bytes() == (motion / "walk" / "hands.parquet").read_bytes()
    video = motion / "walk"
    for name in ("hands.glb", "hands_left.bvh", "hands_right.bvh", "hands.npz"):
        assert (video / name).is_file(), name

    # Each file is the table's hands
    table = tables.read_parquet(video / "hands.parquet")
    vertices = tables.hand_array(table, "vertices")
    doc = gl.GLTF2().load(str(video / "hands.glb"))
    summary = json.loads((video / "summary.json").read_text())
    assert doc.cameras[0].extras["fx"] == pytest.approx(summary["intrinsics"]["fx"])
    npz = np.load(video / "hands.npz")
    np.testing.assert_allclose(npz["times"], np.arange(12) / 30.0)  # frames_fps of a folder of frames
    worst = 0.0
    for side in ("left", "right"):
        rows = table_rows(table, side)
        for frame in (0, 5, 11):
            got = evaluate_mesh(doc, node_named(doc, f"{side}_hand"), frame)
            worst = max(worst, np.abs(got - vertices[rows[frame]] @ OPENCV_TO_YUP.T).max())
        bvh = read_bvh(video / f"hands_{side}.bvh")
        wrist = bvh.positions(0) @ OPENCV_TO_YUP.T
        np.testing.assert_allclose(wrist, tables.hand_array(table, "joints3d")[list(rows.values()), 0], atol=1e-6)
        assert npz[f"{side}_present"].all()  # score_threshold=0: every predicted hand counts
    assert worst < 1e-4, f"glb vs hands.parquet: {worst * 1000:.4f} mm"

    # Asking for a format after a run without it writes it (from the finished windows), the table unchanged
    table_bytes = (plain / "walk" / "hands.parquet").read_bytes()
    again = run_cli(*common, f"infer.output={plain}", "infer.formats=[parquet,npz]")
    assert again.returncode == 0, again.stdout + again.stderr[-3000:]
    assert (plain / "walk" / "hands.npz").is_file() and not (plain / "walk" / "hands.glb").exists()
    assert (plain / "walk" / "hands.parquet").read_bytes() == table_bytes
