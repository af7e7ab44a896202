"""`infer` streaming (vidihand/inference.py, vidihand/api.py, stages/infer.py's workers): windows
streamed per chunk are the whole video's windows, a 4K clip runs in memory that does not grow
with its length, chunks give the bytes of one chunk and resume alone, and high-frame-rate sources
give the 30 fps hands at the shared timestamps. In process, on a seeded tiny model
(tests/tiny_infer.py); the Ray and CLI side is tests/test_infer.py's."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import tiny_infer as ti

from cache_schema import layout, tables


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return ti.tiny_model(tmp_path_factory.mktemp("tiny"))


def test_streamed_chunks_give_the_whole_videos_windows():
    """Any length, any chunk size, a header count that is wrong either way: the chunks' windows
    are `plan_windows`' and hold the same frames, each source frame is owned by one chunk, and a
    chunk prepares (resizes) only its own frames and the T - 1 before it."""
    from vidihand.inference import ChunkFrames, plan_chunks, plan_windows, stream_chunk, window_frames

    T = 5
    for n in (1, 3, 5, 7, 10, 23, 25, 26):
        video = np.arange(n, dtype=np.uint8)[:, None, None, None] * np.ones((1, 2, 2, 3), np.uint8)

        def frames(wanted, video=video):
            for i, frame in enumerate(video):
                yield i, frame if wanted(i, i / 30.0) else None, i / 30.0

        for chunk_windows, count in ((1, n), (2, n), (32, n), (1, n + 7), (2, max(1, n - 6))):
            got, owned = [], []
            for start, stop in plan_chunks(count, T, chunk_windows):
                seen, prepared = ChunkFrames([], [], []), []

                def prepare(frame, prepared=prepared):
                    prepared.append(int(frame[0, 0, 0]))
                    return frame

                for w, clip in stream_chunk(frames, 30.0, prepare, T, start, stop, None, seen):
                    got.append(w)
                    assert np.array_equal(clip, window_frames(video, w)), (n, w)
                owned += seen.source
                end = n if stop is None else min(stop, n)
                assert prepared == list(range(max(0, start - T + 1), end)) or (not seen.source and start >= n)
                assert seen.model == seen.source  # at the source's rate every frame is a model frame
            assert got == plan_windows(n, T), (n, chunk_windows, count)
            assert owned == list(range(n))


def test_frame_sampler_picks_by_timestamp():
    from vidihand.inference import FrameSampler

    def picked(times, source_fps, rate=30.0):
        sampler = FrameSampler(rate, source_fps)
        return [i for i, t in enumerate(times) if sampler(t)]

    assert picked(np.arange(12) / 60, 60) == [0, 2, 4, 6, 8, 10]
    assert picked(np.arange(16) / 120, 120) == [0, 4, 8, 12]
    assert picked(np.round(np.arange(12) / 60, 3), 60) == [0, 2, 4, 6, 8, 10]  # a millisecond clock
    assert picked(np.arange(8) / 15, 15) == list(range(8))  # slower than the model: every frame
    assert picked(np.arange(8) / 60, 60, None) == list(range(8))


def remux_head(source: Path, target: Path, frames: int) -> None:
    """The first `frames` frames of an x264 ultrafast clip (no B-frames) as a clip of their own, by packet copy."""
    import av

    with av.open(str(source)) as src, av.open(str(target), "w") as dst:
        stream = dst.add_stream_from_template(src.streams.video[0])
        for count, packet in enumerate(p for p in src.demux(src.streams.video[0]) if p.size):
            if count == frames:
                break
            packet.stream = stream
            dst.mux(packet)


def test_a_4k_clip_runs_in_memory_that_does_not_grow_with_its_length(tmp_path):
    """3840x2160 H.264 of L and 2L frames through both passes (overlay included), each in a fresh
    process as a worker runs it (tests/tiny_infer.py's main): every frame has its rows and its
    overlay frame, and the peak resident memory (VmHWM) of the two differs by less than 10 %. The
    whole clip at 4K would be 25 MB a frame (the earlier reader held all of them, then a stacked
    copy). Fresh processes: a test process's resident size carries what earlier tests left."""
    import subprocess
    import sys

    import av

    L = 8
    ti.write_clip(tmp_path / "long.mp4", 2 * L, 3840, 2160)
    remux_head(tmp_path / "long.mp4", tmp_path / "short.mp4", L)
    peaks = {}
    for name, frames in (("short", L), ("long", 2 * L)):
        out = tmp_path / name / "out"
        out.parent.mkdir()
        run = subprocess.run(
            [sys.executable, ti.__file__, str(tmp_path / f"{name}.mp4"), str(out)],
            capture_output=True,
            text=True,
            timeout=900,
        )
        assert run.returncode == 0, run.stderr[-3000:]
        measured = json.loads(run.stdout.strip().splitlines()[-1])
        assert measured["frames"] == frames
        peaks[name] = measured["peak_rss"]
        hands = pq.read_table(out / name / "hands.parquet")
        assert hands.column("frame").to_pylist() == [f for f in range(frames) for _ in range(2)]
        with av.open(str(out / name / "overlay.mp4")) as overlay:
            assert sum(1 for _ in overlay.decode(video=0)) == frames
    growth = peaks["long"] / peaks["short"] - 1
    assert abs(growth) < 0.10, {k: f"{v / 2**20:.0f} MiB" for k, v in peaks.items()}


def test_chunks_give_one_chunks_bytes_and_a_lost_chunk_reruns_alone(model, tmp_path):
    """23 frames, windows of 5: one chunk, or five of one window each, write the same hands.parquet,
    overlay and windows. A chunk whose record and window are lost (its worker killed before it
    recorded) is the only one run again, and the result is the same bytes."""
    ti.write_clip(tmp_path / "clip.mp4", 23, 128, 72)
    one, five = tmp_path / "one", tmp_path / "five"
    assert ti.run_video(model, tmp_path / "clip.mp4", one, 32) == [0]
    assert ti.run_video(model, tmp_path / "clip.mp4", five, 1) == [0, 5, 10, 15, 20]
    names = ["hands.parquet", "overlay.mp4"] + [f"windows/{s:07d}.parquet" for s in (0, 5, 10, 15, 18)]
    for name in names:
        assert (one / "clip" / name).read_bytes() == (five / "clip" / name).read_bytes(), name
    summary = json.loads((five / "clip" / "summary.json").read_text())
    assert summary["chunks"] == 5 and summary["windows"] == 5 and summary["frames"] == 23
    before = (five / "clip" / "hands.parquet").read_bytes()
    layout.infer_chunk(five, "clip", 10).unlink()
    layout.infer_window(five, "clip", 10).unlink()
    (five / "clip" / "hands.parquet").unlink()
    stamps = {p.name: p.stat().st_mtime_ns for p in (five / "clip" / "chunks").iterdir()}
    ti.run_video(model, tmp_path / "clip.mp4", five, 1)
    after = {p.name: p.stat().st_mtime_ns for p in (five / "clip" / "chunks").iterdir()}
    assert {name for name in after if after[name] != stamps.get(name)} == {"0000010.json"}
    assert (five / "clip" / "hands.parquet").read_bytes() == before


def test_60_and_120_fps_give_the_30_fps_hands_at_shared_timestamps(model, tmp_path):
    """One motion (a pattern moving with time) filmed at 30, 60 and 120 fps, losslessly (x264 CRF 0),
    so that the frames at shared times are the same pixels. At infer.fps=30 (the default here)
    the model sees every 2nd / 4th frame: at those timestamps the hands equal the 30 fps run's
    (tolerance 1e-6 m, float32 round-off: they are the same model frames); every source frame has
    its two rows at its own time, `model_frame` marks the sampled ones, and an in-between frame's
    rotations lie on the geodesic between its neighbours' (slerp), its presence the nearer one's."""
    import av

    def film(path: Path, fps: int, seconds: float = 0.6):
        width, height = 128, 72
        y, x = np.mgrid[0:height, 0:width]
        with av.open(str(path), "w") as container:
            stream = container.add_stream("libx264", rate=fps)
            stream.width, stream.height, stream.pix_fmt = width, height, "yuv444p"
            stream.codec_context.options = {"crf": "0", "preset": "ultrafast"}
            for i in range(int(round(seconds * fps))):
                t = i / fps
                phase = 2 * np.pi * (x + 90 * t) / width
                img = 127 + 100 * np.stack([np.sin(phase + c) * np.cos(2 * np.pi * y / height) for c in (0, 2, 4)], -1)
                for packet in stream.encode(av.VideoFrame.from_ndarray(img.astype(np.uint8), format="rgb24")):
                    container.mux(packet)
            for packet in stream.encode():
                container.mux(packet)

    def rel(p, q):  # the angle of p^T q, well conditioned near 0 (atan2 of the sine and cosine)
        r = p.astype(np.float64).T @ q.astype(np.float64)
        sine = np.linalg.norm([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2
        return float(np.arctan2(sine, (np.trace(r) - 1) / 2))

    runs = {}
    for fps in (30, 60, 120):
        film(tmp_path / f"f{fps}.mp4", fps)
        # one name for all three, so each window gets the same noise seed (it follows the video's name)
        clip = tmp_path / f"r{fps}" / "clip.mp4"
        clip.parent.mkdir()
        shutil.move(tmp_path / f"f{fps}.mp4", clip)
        ti.run_video(model, clip, tmp_path / f"o{fps}", 32, overlay=False)
        runs[fps] = pq.read_table(tmp_path / f"o{fps}" / "clip" / "hands.parquet")
    base = runs[30]
    assert np.asarray(base.column("model_frame")).all() and base.num_rows == 2 * 18
    for fps, step in ((60, 2), (120, 4)):
        table = runs[fps]
        n = int(round(0.6 * fps))
        assert table.column("frame").to_pylist() == [f for f in range(n) for _ in range(2)]
        assert np.allclose(np.asarray(table.column("time_s"))[::2], np.arange(n) / fps, atol=1e-4)
        flags = np.asarray(table.column("model_frame"))
        assert np.array_equal(flags[::2], np.arange(n) % step == 0)
        shared = table.filter(table.column("model_frame"))
        for name in ("joints3d", "vertices", "global_orient", "hand_pose", "betas"):
            assert np.abs(tables.hand_array(shared, name) - tables.hand_array(base, name)).max() <= 1e-6, (fps, name)
        assert np.array_equal(np.asarray(shared.column("score")), np.asarray(base.column("score")))
        go = tables.hand_array(table, "global_orient").reshape(n, 2, 3, 3)
        score = np.asarray(table.column("score")).reshape(n, 2)
        for f in range(1, n - step, step):  # the frame after a model frame, between it and the next
            a, b = f - 1, f - 1 + step
            w = (f - a) / step
            for slot in range(2):
                total, first = rel(go[a, slot], go[b, slot]), rel(go[a, slot], go[f, slot])
                assert abs(first - w * total) < 1e-4 and abs(rel(go[f, slot], go[b, slot]) - (1 - w) * total) < 1e-4
                assert score[f, slot] == (score[a, slot] if w <= 0.5 else score[b, slot])
    summary = json.loads((tmp_path / "o120" / "clip" / "summary.json").read_text())
    assert summary["model_frames"] == 18 and summary["frames"] == 72 and summary["model_fps"] == 30.0


def test_a_fisheye_sidecar_undistorts_frames_to_its_pinhole(model, tmp_path):
    """Dots rendered through a known Kannala–Brandt camera (OpenCV's own `cv2.fisheye.projectPoints`
    places them) land, after `infer`'s undistortion, on the pinhole projections with the sidecar's
    K within 0.5 px; a clip with that sidecar records the camera its outputs refer to, and its
    joints2d are the pinhole projections of its joints3d."""
    import cv2

    from vidihand.inference import Undistortion, read_lens
    from vidihand.sources.base import Intrinsics, SourceError

    width, height = 640, 480
    k = Intrinsics(300.0, 300.0, 320.0, 240.0)
    coefficients = (-0.03, 0.01, -0.004, 0.0005)
    sidecar = tmp_path / "clip.json"
    sidecar.write_text(
        json.dumps(
            {"fx": 300, "fy": 300, "cx": 320, "cy": 240, "model": "fisheye", "k1": -0.03}
            | dict(zip(("k2", "k3", "k4"), coefficients[1:]))
        )
    )
    lens = read_lens(sidecar)
    assert lens.model == "fisheye" and lens.coefficients == coefficients
    # a grid of rays up to ~40 degrees off the axis
    gx, gy = np.meshgrid(np.linspace(-0.75, 0.75, 7), np.linspace(-0.55, 0.55, 5))
    rays = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], -1)
    K = np.array([[k.fx, 0, k.cx], [0, k.fy, k.cy], [0, 0, 1]])
    raw, _ = cv2.fisheye.projectPoints(rays[:, None], np.zeros(3), np.zeros(3), K, np.array(coefficients))
    raw = raw.reshape(-1, 2)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    image = np.zeros((height, width), np.float64)
    for x, y in raw:
        image += np.exp(-((u - x) ** 2 + (v - y) ** 2) / (2 * 1.5**2))
    frame = np.repeat(np.clip(255 * image, 0, 255).astype(np.uint8)[..., None], 3, axis=-1)
    pinhole = Undistortion(lens, k, width, height)(frame)[..., 0].astype(np.float64)
    expected = rays[:, :2] * [k.fx, k.fy] + [k.cx, k.cy]
    errors = []
    for x, y in expected:
        x0, y0 = int(round(x)), int(round(y))
        patch = pinhole[y0 - 6 : y0 + 7, x0 - 6 : x0 + 7]
        pv, pu = np.mgrid[y0 - 6 : y0 + 7, x0 - 6 : x0 + 7]
        errors.append(np.hypot((patch * pu).sum() / patch.sum() - x, (patch * pv).sum() / patch.sum() - y))
    assert max(errors) <= 0.5, max(errors)
    assert np.hypot(*(raw - expected).T).max() > 10  # the lens moves them: the test could fail
    (tmp_path / "bad.json").write_text(json.dumps({"fx": 1, "fy": 1, "cx": 0, "cy": 0, "model": "fisheye", "p1": 0.1}))
    with pytest.raises(SourceError, match=r"bad.json: \['p1'\] are not coefficients of the fisheye model"):
        read_lens(tmp_path / "bad.json")

    ti.write_clip(tmp_path / "clip.mp4", 5, width, height)
    ti.run_video(model, tmp_path / "clip.mp4", tmp_path / "out", overlay=False)
    hands = pq.read_table(tmp_path / "out" / "clip" / "hands.parquet")
    meta = json.loads(hands.schema.metadata[b"vidihand"])
    assert meta["camera"] == {
        "model": "pinhole",
        "undistorted_from": {"model": "fisheye", **dict(zip(("k1", "k2", "k3", "k4"), coefficients))},
    }
    assert meta["intrinsics"] == {"fx": 300.0, "fy": 300.0, "cx": 320.0, "cy": 240.0}
    joints = tables.hand_array(hands, "joints3d")
    uv = np.asarray(hands.column("joints2d").combine_chunks().flatten()).reshape(-1, 21, 2)
    front = joints[..., 2] > 0.01
    projected = joints[..., :2] / joints[..., 2:] * [k.fx, k.fy] + [k.cx, k.cy]
    assert np.abs(uv[front] - projected[front]).max() <= 0.5
