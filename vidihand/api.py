"""A trained bundle as a Python object: `load_model(...)` then `.predict(video)` (no Ray, no Hydra).

    import vidihand
    model = vidihand.load_model("runs/synthetic/model/L15_s7", backbone="tiny", hand_model="runs/synthetic/hand_model")
    hands = model.predict("clip.mp4")            # a pyarrow Table, infer's hands.parquet columns

`predict` streams (vidihand/inference.py: frames decoded one at a time, resized to the bundle's
size, at most one window at model resolution held) and runs the code the `infer` stage's workers
run: `chunk_rows` per chunk of windows, then `video_rows` to give every source frame its rows.

Frame rate. The model sees frames at `fps` (the bundle's training rate, `bundle.json`'s
`segment.fps`; 30 for bundles that do not record it: the paper's decoder was trained on 30 fps
ARCTIC and HOT3D segments), picked by timestamp (`FrameSampler`). Every source frame still gets
its two rows, at its own time: a frame the model did not see is interpolated between the model
frames around it (rotations by SO(3) slerp, shape, wrist and the score linearly; the hand's
joints and mesh from MANO at the interpolated parameters, placed at the interpolated wrist;
presence, i.e. `score`, is the nearest model frame's, ties to the earlier), and frames after the
last model frame hold it. `model_frame` says which rows the model produced.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from vidihand import inference as inf

# The rate of the paper decoder's training segments (ARCTIC and HOT3D at 30 fps), for bundles that
# do not record theirs.
DEFAULT_TRAINING_FPS = 30.0


def bundle_fps(bundle: dict) -> tuple[float, str]:
    """(the frame rate the bundle's decoder was trained at, where that came from: bundle | default)."""
    fps = (bundle.get("segment") or {}).get("fps")
    return (float(fps), "bundle") if fps else (DEFAULT_TRAINING_FPS, "default")


class HandModel:
    """A bundle's backbone (extraction to the tap), decoder and MANO pair, ready to run on frames."""

    def __init__(self, backbone, decoder, prompt, bundle: dict, hand_models: dict, device):
        self.backbone, self.decoder, self.prompt = backbone, decoder, prompt
        self.bundle, self.hand_models, self.device = bundle, hand_models, device
        self.faces = {side: m.faces for side, m in hand_models.items()}

    @classmethod
    def from_bundle(cls, folder, bundle: dict, backbone_config: dict, hand_model, device: str = "cpu") -> HandModel:
        """From a bundle's folder and its bundle.json, a backbone config (its `vace_checkpoint`
        already pointing at the bundle's file, if any) and the MANO folder."""
        import torch
        from safetensors.torch import load_file

        from cache_schema import bundle as bundle_format
        from vidihand.backbone import build_backbone
        from vidihand.decoder import DecoderConfig, HandDecoder
        from vidihand.hands.mano import load_hand_models

        files = bundle_format.bundle_files(Path(folder), bundle)
        hand_models = load_hand_models(hand_model)
        decoder = HandDecoder(DecoderConfig.from_dict(bundle["decoder"]), hand_models)
        decoder.load_state_dict(load_file(str(files.decoder)))
        return cls(
            build_backbone(backbone_config, device=device),
            decoder.to(device).eval(),
            load_file(str(files.prompt))["prompt_embeds"],
            bundle,
            hand_models,
            torch.device(device),
        )

    @property
    def window(self) -> int:
        return int(self.bundle["segment"]["num_frames"])

    def geometry(self, width: int, height: int):
        from vidihand.sources import preprocess as pre

        prep = self.bundle["preprocess"]
        return pre.frame_geometry(width, height, int(prep["height"]), int(prep.get("pad_multiple", 16)))

    def predict_window(self, frames: np.ndarray, w: inf.Window, video: str, k_pad, geo, seconds: dict, keep=None):
        """One window's [T, h, w, 3] model frames → the kept frames' `hands` rows (frame = model frame).

        Features stay in memory (one sampling pass to the tap), cast as the cache stores them so
        that streamed and cached features decode alike; with `keep` (a path) they are also saved."""
        import torch

        from cache_schema import segments as seg
        from cache_schema.storage import locate
        from vidihand.backbone.cast import from_cache_array, to_cache_array

        bundle = self.bundle
        sampler = {k: v for k, v in bundle["sampler"].items() if k != "schedule"}
        sid = seg.segment_id("video", video, w.start)  # the id decode gives this window: the same noise seed
        activations = self.backbone.extract_segment(
            frames, sid, self.prompt, [bundle["tap"]], sampler=sampler, timings=seconds
        )
        t0 = time.perf_counter()
        dtype = bundle.get("features_dtype") or "float32"
        array = to_cache_array(activations[bundle["tap"]], dtype)  # bfloat16: its uint16 bits, as cached
        if keep is not None:
            storage, key = locate(keep)
            with storage.atomic_write(key) as fh:  # the same .npy bytes: a file renamed in, or one PUT
                np.save(fh, array)
        seconds["features_copy"] = seconds.get("features_copy", 0.0) + time.perf_counter() - t0
        t0 = time.perf_counter()
        x = from_cache_array(array, dtype).float()[None].to(self.device)
        k = torch.tensor([[k_pad.fx, k_pad.fy, k_pad.cx, k_pad.cy]], dtype=torch.float32, device=self.device)
        size = torch.tensor([[geo.width, geo.height]], dtype=torch.float32, device=self.device)
        with torch.no_grad():
            out = self.decoder(x, k, w.length, image_size=size)
        table = inf.decoder_hands(out, video, range(w.keep_from - w.start, w.keep_to - w.start), first_frame=w.start)
        seconds["decoder"] = seconds.get("decoder", 0.0) + time.perf_counter() - t0
        return table

    def chunk_rows(
        self, frames, info: inf.InputInfo, k, video: str, start: int, stop, rate, seen, seconds, stored=None
    ):
        """The rows of one chunk's windows, streamed: (Window, its kept model frames' rows).

        Args:
            frames: `wanted -> iterator of (index, RGB or None, seconds)` (`inf.iter_input` bound to a file).
            info: the input's `InputInfo` (size, nominal rate).
            k: intrinsics of the original frames.
            start, stop, rate, seen: as `inf.stream_chunk`.
            stored: `Window -> (rows or None, path to keep its features or None)`: a finished window's rows
                are reused (resume), the model does not run for it.
        """
        from vidihand.sources import preprocess as pre

        geo = self.geometry(info.width, info.height)
        k_pad = pre.preprocess_intrinsics(k, geo)

        def prepare(frame):
            t0 = time.perf_counter()
            out = pre.preprocess_frame(frame, geo)
            seconds["preprocess"] = seconds.get("preprocess", 0.0) + time.perf_counter() - t0
            return out

        for w, clip in inf.stream_chunk(frames, info.fps, prepare, self.window, start, stop, rate, seen):
            rows, keep = stored(w) if stored else (None, None)
            yield w, rows if rows is not None else self.predict_window(clip, w, video, k_pad, geo, seconds, keep)

    def predict(
        self,
        video,
        times=None,
        intrinsics=None,
        fps: float | None = None,
        frames_fps: float = 30.0,
        hfov_deg: float | None = None,
        name: str | None = None,
    ):
        """Both hands in every frame of a video: a pyarrow Table with infer's hands.parquet columns.

        Args:
            video: a video file or a folder of frames (streamed), or frames [N, H, W, 3] RGB uint8.
            times: [N] seconds of the frames of an array (default: i / frames_fps).
            intrinsics: {fx, fy, cx, cy} in original pixels; else a file's sidecar, `hfov_deg`, else the default.
            fps: the model's frame rate (default: the bundle's training rate, `bundle_fps`).
            frames_fps: the rate of a folder of frames (and of an array without times).
            name: the video's name in the rows' `segment_id` (and the model's per-window noise seed).
        """
        frames, info, k, name = self._source(video, times, intrinsics, frames_fps, hfov_deg, name)
        rate = bundle_fps(self.bundle)[0] if fps is None else float(fps)
        seen = inf.ChunkFrames([], [], [])
        windows = list(self.chunk_rows(frames, info, k, name, 0, None, rate, seen, {}))
        return video_rows(
            [rows for _, rows in windows], np.asarray(seen.times), np.asarray(seen.model), k, self.hand_models
        )

    def _source(self, video, times, intrinsics, frames_fps, hfov_deg, name):
        """(frames: `wanted -> iterator`, InputInfo, intrinsics, name) of a path or an array."""
        from vidihand.sources.base import Intrinsics, sanitize_sequence_name

        if isinstance(video, (str, Path)):
            path = Path(video)
            info = inf.probe_input(path, frames_fps)
            k, source = inf.resolve_intrinsics(path, info.width, info.height, intrinsics, hfov_deg)
            undistort = inf.input_lens(path, k, info.width, info.height) if source == "sidecar" else None
            name = name or sanitize_sequence_name(path.name if path.is_dir() else path.stem)
            return (lambda wanted: inf.iter_input(path, info, wanted, undistort)), info, k, name
        array = np.asarray(video)
        if array.ndim != 4 or array.shape[-1] != 3 or array.dtype != np.uint8:
            raise ValueError(f"frames must be [N, H, W, 3] RGB uint8, got {array.shape} {array.dtype}")
        t = np.arange(len(array)) / float(frames_fps) if times is None else np.asarray(times, np.float64)
        if len(t) != len(array) or (len(t) > 1 and not np.all(np.diff(t) > 0)):
            raise ValueError(f"times must be {len(array)} increasing seconds, one per frame")
        fps = 1.0 / float(np.median(np.diff(t))) if len(t) > 1 else float(frames_fps)
        info = inf.InputInfo("frames", fps, array.shape[2], array.shape[1], 0, len(array))
        if intrinsics:
            k = Intrinsics(*(float(intrinsics[key]) for key in ("fx", "fy", "cx", "cy")))
        else:
            k = inf.hfov_intrinsics(info.width, info.height, inf.DEFAULT_HFOV_DEG if hfov_deg is None else hfov_deg)

        def frames(wanted):
            for i, frame in enumerate(array):
                yield i, frame if wanted(i, float(t[i] - t[0])) else None, float(t[i] - t[0])

        return frames, info, k, name or "frames"


def load_model(bundle_folder, backbone="tiny", hand_model=None, device: str = "cpu", backbone_path=None) -> HandModel:
    """A bundle (`model/{tap}/` as `export` writes it) with the backbone and MANO files it was trained with.

    Args:
        bundle_folder: the bundle's folder (bundle.json and its files, checked by their SHA-256).
        backbone: "tiny" (the demo's seeded random-init Wan2.1-VACE), "wan2_1_vace_1_3b" (with
            `backbone_path`, the diffusers folder), or a backbone config dict as conf/backbone/*.yaml holds.
        hand_model: the MANO folder (MANO_LEFT.pkl, MANO_RIGHT.pkl) the bundle was trained with.
        device: torch device, e.g. "cuda".
    """
    from cache_schema import bundle as bundle_format
    from vidihand.backbone.configs import TINY_BACKBONE, WAN2_1_VACE_1_3B_BACKBONE, config_copy

    if hand_model is None:
        raise ValueError("load_model needs hand_model=the MANO folder the bundle was trained with")
    folder = Path(bundle_folder)
    bundle = bundle_format.read_bundle(folder)
    named = {"tiny": TINY_BACKBONE, "wan2_1_vace_1_3b": WAN2_1_VACE_1_3B_BACKBONE}
    if isinstance(backbone, str):
        if backbone not in named:
            raise ValueError(f"backbone={backbone!r}: give one of {sorted(named)} or a config dict")
        config = config_copy(named[backbone])
    else:
        config = {k: v for k, v in dict(backbone).items() if k not in ("sampler", "default_taps")}
    if backbone_path is not None:
        config["path"] = str(backbone_path)
    vace = bundle_format.bundle_files(folder, bundle).vace
    config["vace_checkpoint"] = str(vace) if vace is not None else None
    return HandModel.from_bundle(folder, bundle, config, hand_model, device)


# --------------------------------------------------------------------------- every source frame


def video_rows(windows, times: np.ndarray, model: np.ndarray, k, hand_models: dict):
    """Every source frame's rows as one table (`iter_video_rows` concatenated)."""
    import pyarrow as pa

    return pa.concat_tables(list(iter_video_rows(windows, times, model, k, hand_models)))


def iter_video_rows(windows, times: np.ndarray, model: np.ndarray, k, hand_models: dict):
    """infer's rows for every source frame, one table per stretch of model frames (streamed: at
    most a window's rows and the next window's first frame held).

    Args:
        windows: the windows' rows in order (`frame` = model frame), each window's kept model frames.
        times: [N] seconds of every source frame.
        model: [N] each source frame's model frame, -1 for a frame the model did not see (frame 0 is one).
        k: intrinsics of the original frames.
        hand_models: {side: MANO layer}, for the joints and mesh of interpolated frames.
    """
    source_of = np.flatnonzero(model >= 0)  # model frame -> its source frame
    pending = None  # a window's last model frame: the frames after it need the next window's first
    for rows in windows:
        frame = np.asarray(rows.column("frame"), np.int64)
        if pending is not None:
            yield _expand(pending, rows.filter(_mask(frame == frame.min())), times, source_of, k, hand_models)
        body, pending = rows.filter(_mask(frame < frame.max())), rows.filter(_mask(frame == frame.max()))
        if body.num_rows:
            yield _expand(body, pending, times, source_of, k, hand_models)
    if pending is not None:
        yield _expand(pending, None, times, source_of, k, hand_models)


def _mask(values: np.ndarray):
    import pyarrow as pa

    return pa.array(values, pa.bool_())


# The decoder's per-row outputs (inf.ROW_OUTPUTS), as arrays [rows, ...].
_ARRAYS = inf.ROW_OUTPUTS


def _expand(rows, following, times: np.ndarray, source_of: np.ndarray, k, hand_models: dict):
    """Rows of consecutive model frames (2 per frame: left, right) → the rows of their source
    frames and of the unseen source frames after each, interpolated towards the next model frame
    (its rows in `rows`, or `following` for the last; None: the video's last model frame, held)."""
    from cache_schema import tables

    frame = np.asarray(rows.column("frame"), np.int64)
    values = {name: tables.hand_array(rows, name) for name in _ARRAYS}
    score = np.asarray(rows.column("score"), np.float64)
    if following is not None:  # the next model frame appended: frame j + 1 is always at 2j + 2
        values = {n: np.concatenate([v, tables.hand_array(following, n)]) for n, v in values.items()}
        score = np.concatenate([score, np.asarray(following.column("score"), np.float64)])
    sides = rows.column("side").to_pylist()[:2]
    segment = rows.column("segment_id")[0].as_py()
    out: dict[str, list] = {name: [] for name in ("segment_id", "frame", "side", "score", *_ARRAYS)}
    flags = []
    for j in range(len(frame) // 2):
        m = int(frame[2 * j])
        src = int(source_of[m])
        end = int(source_of[m + 1]) if m + 1 < len(source_of) else len(times)
        here = {n: v[2 * j : 2 * j + 2] for n, v in values.items()}
        for s in range(src, end):
            got, sc = here, score[2 * j : 2 * j + 2]
            if s > src and m + 1 < len(source_of):  # between model frames m and m + 1
                w = float((times[s] - times[src]) / (times[end] - times[src]))
                there = {n: v[2 * j + 2 : 2 * j + 4] for n, v in values.items()}
                got = interpolate(here, there, w, [hand_models[side] for side in sides])
                # presence: the nearest model frame's (a tie, within a microsecond of clock round-off: the earlier)
                nearer_next = times[end] - times[s] < times[s] - times[src] - 1e-6
                sc = score[2 * j + 2 : 2 * j + 4] if nearer_next else sc
            for slot in range(2):
                out["segment_id"].append(segment)
                out["frame"].append(s)
                out["side"].append(sides[slot])
                out["score"].append(float(sc[slot]))
                for n in _ARRAYS:
                    out[n].append(got[n][slot])
                flags.append(s == src)
    return inf.assemble_rows(tables.hands_table(**out), times, k, np.asarray(flags))


def interpolate(a: dict, b: dict, w: float, layers: list) -> dict:
    """Both slots a fraction w of the way from model frame a to b ({name: [2, ...]}): rotations by
    SO(3) slerp, betas and the wrist linearly, joints and vertices from MANO at those parameters
    placed at the wrist (MANO's outputs are wrist-relative; the decoder's wrist is joints3d[0])."""
    import torch

    from vidihand.motion.world import slerp

    out: dict[str, list] = {n: [] for n in _ARRAYS}
    for slot, layer in enumerate(layers):
        go = slerp(
            a["global_orient"][slot].reshape(1, 3, 3).astype(np.float64),
            b["global_orient"][slot].reshape(1, 3, 3).astype(np.float64),
            np.full(1, w),
        )
        hp = slerp(
            a["hand_pose"][slot].reshape(15, 3, 3).astype(np.float64),
            b["hand_pose"][slot].reshape(15, 3, 3).astype(np.float64),
            np.full(15, w),
        )
        betas = (1 - w) * a["betas"][slot].astype(np.float64) + w * b["betas"][slot].astype(np.float64)
        wrist = (1 - w) * a["joints3d"][slot][0].astype(np.float64) + w * b["joints3d"][slot][0].astype(np.float64)
        with torch.no_grad():
            mano = layer(
                torch.from_numpy(go).float(),
                torch.from_numpy(hp[None]).float(),
                torch.from_numpy(betas[None]).float(),
            )
        out["global_orient"].append(go)
        out["hand_pose"].append(hp)
        out["betas"].append(betas)
        out["joints3d"].append(mano.joints[0].double().numpy() + wrist)
        out["vertices"].append(mano.vertices[0].double().numpy() + wrist)
    return {n: np.stack(v) for n, v in out.items()}
