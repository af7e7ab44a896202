"""`infer`: a model bundle + the user's videos → both hands, every frame, per video.

    python -m pipeline run stage=infer infer.inputs=[DIR_OR_FILES...] infer.model=PATH
        backbone=... backbone.path=... hand_model=... hand_model.path=...

One work item per input video (mp4/mov/mkv/avi or a folder of frames), on a pool of actors
that each hold the backbone and the decoder. In the worker, frames are preprocessed as the
bundle's training data was, cut into windows of the bundle's segment length
(vidihand/inference.py states the window, overlap and padding rules), and each window's
features go from the extractor (one sampling pass, early exit at the tap) straight to the
decoder in memory; no feature cache is written. Each finished window's rows are kept under
`windows/` so that a killed run resumes per window; `hands.parquet`, `overlay.mp4` (unless
`infer.overlay=false`) and `summary.json` are written last. The output folder's provenance is
the bundle's hash: a second run with another bundle into the same output is refused
unless `force=true`.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from cache_schema import artifact as art
from cache_schema import bundle as bundle_format
from cache_schema import layout, tables
from cache_schema.storage import locate, location, on_object_store, stage_input, staged_output
from pipeline.actor_setup import actor_resources, configure_actor
from pipeline.context import RunContext
from pipeline.identity import backbone_identity, hand_model_hash, with_recorded_weights
from pipeline.stage import ItemizedStage, PipelineError, Plan, WorkItem, record_done, register
from stages.common import group_values, hand_model_folder, hand_model_source, looking_settings, viewer_problem

log = logging.getLogger("pipeline.infer")


@dataclass(frozen=True)
class InferSettings:
    """conf/stages/infer.yaml, read once per call (`stage_group`: a missing key is named);
    `qualitative` and `recording` are parsed by `_looking`, as evaluate's are."""

    inputs: list[str]  # video files, frame folders, folders of either (a single string is one input)
    model: str | None  # the bundle folder; None: this run's model/{decoder.tap}/
    output: str | None  # None: ${paths.root}/infer
    intrinsics: dict | None  # {fx, fy, cx, cy} in original pixels
    hfov_deg: float | None  # else a horizontal field of view
    frames_fps: float  # frame rate of folders of frames
    fps: float | None  # the model's frame rate; None: the bundle's training rate (30 where it records none)
    chunk_windows: int  # windows per chunk: the unit of parallel work and of resume within a video
    score_threshold: float  # a hand counts as present above this score
    keep_features: bool  # also save each window's features
    overlay: bool  # write overlay.mp4
    formats: list[str]  # the motion files beside hands.parquet (vidihand/motion: glb, bvh, npz, fbx)
    camera_poses: dict | str | None  # trajectories for the world frame (vidihand/motion/camera_poses.py)
    num_cpus: float  # per actor: its torch threads
    num_gpus: float  # per actor

    @classmethod
    def from_config(cls, cfg: dict) -> InferSettings:
        v = group_values(cls, cfg, "infer")
        inputs = v["inputs"] or []
        return cls(
            **v
            | {
                "inputs": [inputs] if isinstance(inputs, str) else list(inputs),
                "frames_fps": float(v["frames_fps"]),
                "fps": None if v["fps"] is None else float(v["fps"]),
                "chunk_windows": int(v["chunk_windows"]),
                "score_threshold": float(v["score_threshold"]),
                "keep_features": bool(v["keep_features"]),
                "overlay": bool(v["overlay"]),
                "formats": list(v["formats"] or ["parquet"]),
            }
        )


def motion_formats_problem(formats: list[str]) -> str | None:
    """Why `infer.formats` cannot be written here, decided before any video is read: an unknown
    name, or fbx without Blender's bpy (the `blender` extra); else None."""
    import importlib.util

    from vidihand.motion.fbx import BLENDER_MISSING
    from vidihand.motion.files import format_problem

    problem = format_problem(formats)
    if problem:
        return f"infer.{problem}"
    if "fbx" in formats and importlib.util.find_spec("bpy") is None:
        return f"infer.formats={formats} asks for fbx: {BLENDER_MISSING}"
    return None


def bundle_folder(ctx: RunContext) -> Path:
    """`infer.model`, else this run's bundle of `decoder.tap` (`model/{tap}/`, as `export` writes it)."""
    chosen = InferSettings.from_config(ctx.cfg).model
    return location(chosen) if chosen else ctx.layout.model(ctx.cfg["decoder"]["tap"])


def load_bundle(folder: Path) -> dict:
    """bundle.json of a model bundle, checked whole (cache_schema/bundle.py); a bad one is this stage's error."""
    try:
        return bundle_format.read_bundle(folder)
    except bundle_format.BundleError as exc:
        raise PipelineError(str(exc)) from None


class InferStage(ItemizedStage):
    object_store = True  # inputs, bundle and outputs may be on an object store (docs/object_storage.md)
    name = "infer"
    upstream = ()
    in_all = False  # runs on the user's videos, with a bundle: never part of stage=all
    description = "a model bundle on your videos: hands.parquet and summary.json per video"
    work_fn = "stages.infer:infer_item"
    actor_setup = "stages.infer:setup_actor"

    def config_problems(self, ctx: RunContext, running: frozenset[str]) -> list[str]:
        """A malformed `infer.qualitative`, its frames not frame numbers, a recording without rerun, or
        motion files this installation cannot write (an unknown format, fbx without Blender's bpy)."""
        try:
            looking = _looking(self.settings(ctx))
            formats = InferSettings.from_config(ctx.cfg).formats
        except PipelineError as exc:
            return [str(exc)]
        found = [viewer_problem("infer")] if looking["recording"] else []
        found.append(motion_formats_problem(formats))
        return [p for p in found if p]

    def _bundle(self, ctx: RunContext) -> tuple[Path, dict]:
        folder = bundle_folder(ctx)
        return folder, ctx.once(("bundle", str(folder)), lambda: load_bundle(folder))

    def _backbone_config(self, ctx: RunContext, folder: Path, bundle: dict) -> dict:
        bb = {k: v for k, v in ctx.cfg["backbone"].items() if k not in ("sampler", "default_taps")}
        vace = bundle_format.bundle_files(folder, bundle).vace
        # the backbone reads the file: a bundle on an object store lends a node-local copy of it
        bb["vace_checkpoint"] = str(stage_input(vace)) if vace is not None else None
        return bb

    def plan(self, ctx: RunContext) -> Plan:
        from vidihand.motion.camera_poses import camera_poses_for
        from vidihand.sources.base import sanitize_sequence_name
        from vidihand.sources.listing import list_inputs

        s = InferSettings.from_config(ctx.cfg)
        folder, bundle = self._bundle(ctx)
        inputs = s.inputs
        if not inputs:
            raise PipelineError("infer.inputs is empty: name video files or folders, e.g. infer.inputs=[clips/]")
        items, names = [], {}
        staged = {str(stage_video(i)): str(i) for i in inputs if on_object_store(i)}  # local copy -> URL
        local = [k for i in inputs for k in _key_of(staged, i)]
        found, skipped = list_inputs(local)  # thumbnails, proxies, notes: listed, not failed
        for path in found:
            name = sanitize_sequence_name(path.name if path.is_dir() else path.stem)
            if name in names:
                raise PipelineError(f"inputs {names[name]} and {path} both give the video name {name!r}; rename one")
            source = _source_of(staged, path)  # the object-store URL a worker stages on its own node
            names[name] = source or path
            try:  # the world frame: this video's camera trajectory, if it has one
                poses = camera_poses_for(s.camera_poses, name, path)
            except ValueError as exc:
                raise PipelineError(str(exc)) from None
            payload = {"video": name, "path": str(path), "source": source, "camera_poses": poses and poses.as_dict()}
            items.append(WorkItem(name, payload))
        output = location(s.output) if s.output else ctx.layout.infer
        provenance = {
            "schema": layout.INFER.name,
            "version": layout.INFER.version,
            "bundle_sha256": bundle_format.bundle_sha256(folder),
            "intrinsics": s.intrinsics,
            "hfov_deg": s.hfov_deg,
            "frames_fps": s.frames_fps,
            "fps": s.fps,
        }
        if s.camera_poses is not None:  # only when set: outputs made before the setting keep their provenance
            provenance["camera_poses"] = s.camera_poses
        data = {"bundle": bundle, "folder": folder, "looking": _looking(self.settings(ctx)), "formats": s.formats}
        data["skipped"] = [{"path": _source_of(staged, e.path) or str(e.path), "reason": e.reason} for e in skipped]
        return Plan(output, layout.INFER, provenance, items, data=data)

    def run(self, ctx: RunContext, runtime) -> int:
        """As every itemized stage; then what the input folders held besides videos and frame folders
        is listed (printed, and `skipped.json` in the output folder), not failed."""
        plan = self.planned(ctx)
        code = super().run(ctx, runtime)
        report_skipped(plan.root, plan.data["skipped"])
        return code

    def fresh(self, plan: Plan, item: WorkItem, record: dict) -> bool:
        """A finished video has the panels this run asks for, and its recording when one is asked for
        (else it is redone from its finished windows: only the outputs after the model are rewritten)."""
        info = record.get("info") or {}
        done, wanted = info.get("looked") or {}, _looked(plan.data["looking"])
        recorded = bool(done.get("recording")) or not wanted["recording"]
        # The motion files this run asks for were written (a record from before formats were
        # recorded wrote hands.parquet only): `infer.formats=[parquet,glb]` after a parquet-only
        # run writes the glb from the finished windows instead of calling the video complete.
        written = set(info.get("formats") or ["parquet"])
        return done.get("qualitative") == wanted["qualitative"] and recorded and set(plan.data["formats"]) <= written

    def prepare(self, ctx: RunContext, plan: Plan) -> None:
        """Refuse a bundle made for another backbone or hand model, naming both."""
        bundle, folder = plan.data["bundle"], plan.data["folder"]
        bb = self._backbone_config(ctx, folder, bundle)
        given = ctx.once(("backbone_identity", art.stable_hash(bb)), lambda: backbone_identity(bb))
        if given != bundle["backbone"]:
            diff = art.describe_difference(bundle["backbone"], given)
            raise PipelineError(
                f"model bundle {folder} was made for backbone {art.stable_hash(bundle['backbone'])[:16]}, but "
                f"backbone={ctx.cfg['backbone'].get('source')} (path {ctx.cfg['backbone'].get('path')}) is "
                f"{art.stable_hash(given)[:16]} ({diff}); pass the backbone the bundle was trained with"
            )
        hm = hand_model_hash(hand_model_folder(ctx.cfg))
        if bundle.get("hand_model_sha256") and hm != bundle["hand_model_sha256"]:
            raise PipelineError(
                f"model bundle {folder} was trained with hand model {bundle['hand_model_sha256'][:16]}, "
                f"hand_model.path={ctx.cfg['hand_model']['path']} is {hm[:16]}; pass the MANO files it was trained with"
            )

    def actor_payload(self, ctx: RunContext, plan: Plan) -> dict:
        s = InferSettings.from_config(ctx.cfg)
        folder, bundle = plan.data["folder"], plan.data["bundle"]
        return {
            # the weights' hashes the bundle records (prepare checked them equal to this backbone's)
            "backbone": with_recorded_weights(self._backbone_config(ctx, folder, bundle), bundle["backbone"]),
            "bundle": bundle,
            "bundle_folder": str(folder),
            "bundle_sha256": plan.provenance_inputs["bundle_sha256"],
            "hand_model": hand_model_source(ctx.cfg),
            **actor_resources(s.num_cpus, s.num_gpus),
        }

    def payloads(self, ctx: RunContext, plan: Plan, todo: list[WorkItem]) -> list[dict]:
        s = InferSettings.from_config(ctx.cfg)
        common = {
            "root": str(plan.root),
            "intrinsics": s.intrinsics,
            "hfov_deg": s.hfov_deg,
            "frames_fps": s.frames_fps,
            "fps": s.fps,
            "score_threshold": s.score_threshold,
            "overlay": s.overlay,
            "keep_features": s.keep_features,
            "looking": _looking(self.settings(ctx)),
            "formats": s.formats,
        }
        return [dict(it.payload, item_id=it.item_id, **common) for it in todo]

    def verify(self, plan: Plan, item: WorkItem, record: dict) -> bool:
        path = layout.infer_video(plan.root, item.item_id) / layout.INFER_HANDS
        return path.exists() and art.file_sha256(path) == record["checksum"]

    def _execute(self, ctx: RunContext, plan: Plan, todo: list[WorkItem], runtime) -> list[dict]:
        """Two passes over the videos to run. First their chunks (`infer_chunk`: the windows of
        `infer.chunk_windows` windows each, cut from the header's frame count) on the pool of
        model-holding actors, all videos' chunks in one queue, so that one long video keeps every
        actor busy; a chunk whose record is on disk is not run again. Then each video whose chunks
        all finished is assembled (`infer_item`) on actors holding only the MANO pair. The bar
        counts frames (all videos'), advanced per finished window; a video with a failed chunk
        fails with that chunk's error."""
        from vidihand.inference import plan_chunks

        s, actors = InferSettings.from_config(ctx.cfg), int(self.settings(ctx).get("num_actors", 1))
        window = int(plan.data["bundle"]["segment"]["num_frames"])
        counts = {it.item_id: count_frames(Path(it.payload["path"])) for it in todo}
        payloads = {p["item_id"]: p for p in self.payloads(ctx, plan, todo)}
        injected = dict(ctx.cfg.get("faults") or {})  # test-only fault injection (pipeline/faults.py)
        planned = {video: plan_chunks(counts[video], window, s.chunk_windows) for video in payloads}
        starts = {video: [start for start, _ in chunks] for video, chunks in planned.items()}
        progress = FrameProgress(plan.root, counts, window, starts)
        chunks = [
            dict(payload, item_id=f"{video}#{start}", start=start, stop=stop)
            for video, payload in payloads.items()
            for start, stop in planned[video]
            if not layout.infer_chunk(plan.root, video, start).exists()
        ]
        failed: dict[str, str] = {}
        if chunks:
            setup = self.actor_payload(ctx, plan)
            done = _WithProgress(runtime, progress).map_actors(
                self.name, self.actor_setup, setup, "stages.infer:infer_chunk", chunks, actors, s.num_cpus, s.num_gpus
            )
            for m in done:
                video, start = m["item"].rsplit("#", 1)
                if not m.get("ok") and video not in failed:
                    failed[video] = m["error"] if start == "0" else f"chunk from model frame {start}: {m['error']}"
        manifests = [{"item": video, "ok": False, "error": error} for video, error in failed.items()]
        assemble = [
            dict(p, chunks=starts[video], **({"faults": injected} if injected else {}))
            for video, p in payloads.items()
            if video not in failed
        ]
        if assemble:
            setup = {k: v for k, v in self.actor_payload(ctx, plan).items() if k != "backbone"}
            manifests += runtime.map_actors(
                self.name, "stages.infer:setup_assembler", setup, self.work_fn, assemble, actors, s.num_cpus, 0
            )
        return manifests


def _looking(settings: dict) -> dict:
    """`infer.qualitative` and `infer.recording` (stages/common.py), its frames as frame numbers."""
    looking = looking_settings(settings, "infer")
    frames = looking["frames"]
    if not all(isinstance(f, int) and not isinstance(f, bool) and f >= 0 for f in frames):
        raise PipelineError(f"infer.qualitative.frames={frames!r}: allowed: frame numbers of the videos, e.g. [0, 40]")
    return looking


def _looked(looking: dict) -> dict:
    """What a video's completion record says was drawn: compared with the plan's wish by `fresh`."""
    return {
        "qualitative": [looking["count"], looking["frames"], looking["cell_height"]],
        "recording": looking["recording"],
    }


def report_skipped(root: Path, skipped: list[dict]) -> None:
    """`skipped.json` (a list of {path, reason}, empty when nothing was skipped) and a line per entry."""
    art.atomic_write_text(location(root) / layout.INFER_SKIPPED, json.dumps(skipped, indent=1))
    if skipped:
        entries = "entry" if len(skipped) == 1 else "entries"
        print(f"infer: skipped {len(skipped)} {entries} that are not videos or frame folders:")
        for entry in skipped:
            print(f"  - {entry['path']}: {entry['reason']}")


def stage_video(url) -> Path:
    """A node-local copy of an input video (a file, or a folder of frames or videos) on an object
    store, with the file's intrinsics sidecar (`<name>.json`) beside it when the store has one."""
    from vidihand.inference import sidecar_path

    loc = location(url)
    local = stage_input(loc)
    if local.is_file():
        sidecar = loc.with_name(sidecar_path(Path(loc.name)).name)
        if sidecar.is_file():
            target = sidecar_path(local)
            if not target.exists() or target.read_bytes() != sidecar.read_bytes():
                target.write_bytes(sidecar.read_bytes())
    return local


def _key_of(staged: dict, value) -> list:
    """`[the local copy of value]` when it was staged, else `[value]`."""
    for key, url in staged.items():
        if url == str(value):
            return [key]
    return [value]


def _source_of(staged: dict, path: Path) -> str | None:
    """The object-store URL of a found input whose local copy lies in a staged input, else None."""
    for key, url in staged.items():
        if str(path) == key:
            return url
        if str(path).startswith(key + os.sep):
            return f"{url.rstrip('/')}/{Path(path).relative_to(key).as_posix()}"
    return None


def count_frames(path: Path) -> int:
    """Frames of an input as its header says (0 where it cannot be read: the worker names the problem)."""
    from vidihand.sources.base import SourceError
    from vidihand.sources.video import images_in, probe_header

    try:
        return len(images_in(path)) if path.is_dir() else probe_header(path, "re-encode it").count
    except (SourceError, OSError):
        return 0


class FrameProgress:
    """Frames of the videos whose windows are on disk (`windows/*.parquet`, each worth the frames it
    keeps), polled on the driver: the workers send nothing, and a resumed run starts at what is done.
    The totals come from the headers, so a file whose header overstates its length ends short of 100 %.
    With `chunks` ({video: its chunks' first model frames}), a video whose chunk records are all on
    disk counts the source frames they own: exact where `infer.fps` leaves frames to interpolate
    (the windows then count model frames)."""

    unit = "frame"

    def __init__(self, root: Path, frames: dict[str, int], window: int, chunks: dict[str, list[int]] | None = None):
        from vidihand.inference import plan_windows

        self.root, self.total = location(root), sum(frames.values())
        self.frames, self.chunks = frames, chunks or {}
        self.kept = {  # video -> {window file name: frames it keeps}
            video: {
                layout.infer_window(root, video, w.start).name: w.keep_to - w.keep_from for w in plan_windows(n, window)
            }
            for video, n in frames.items()
            if n > 0
        }
        self.done: dict[str, int] = {}  # video -> frames of its windows found so far
        self.complete: set[str] = set()

    def _listing(self, folder) -> set[str] | None:
        try:  # one scandir, or one listing on an object store
            if isinstance(folder, Path):
                return {e.name for e in os.scandir(folder)}
            return {p.name for p in folder.iterdir()}
        except FileNotFoundError:
            return None

    def poll(self) -> int:
        for video, kept in self.kept.items():
            if video in self.complete:
                continue
            starts = self.chunks.get(video)
            if starts:
                records = [layout.infer_chunk(self.root, video, s) for s in starts]
                if {r.name for r in records} <= (self._listing(records[0].parent) or set()):
                    self.done[video] = sum(len(json.loads(r.read_text())["source"]) for r in records)
                    self.complete.add(video)
                    continue
            names = self._listing(layout.infer_window(self.root, video, 0).parent)
            if names is None:
                continue
            found = sum(frames for name, frames in kept.items() if name in names)
            self.done[video] = min(found, self.frames[video])
            if not starts and all(name in names for name in kept):
                self.complete.add(video)
        return sum(self.done.values())


class _WithProgress:
    """The runtime, with `progress` handed to its actor pool (ItemizedStage._execute left as it is)."""

    def __init__(self, runtime, progress: FrameProgress):
        self._runtime, self._progress = runtime, progress

    def __getattr__(self, name):
        return getattr(self._runtime, name)

    def map_actors(self, *args, **kwargs):
        return self._runtime.map_actors(*args, progress=self._progress, **kwargs)


# --------------------------------------------------------------------------- actor side


def setup_actor(payload: dict) -> dict:
    """A chunk worker: the bundle's model (`vidihand.api.HandModel`, what `vidihand.load_model` builds)."""
    from vidihand.api import HandModel

    device = configure_actor(payload)
    bundle = payload["bundle"]
    folder = stage_input(payload["bundle_folder"])  # on a store: this node's copy
    files = bundle_format.bundle_files(folder, bundle)
    backbone = payload["backbone"]
    if on_object_store(payload["bundle_folder"]) and backbone.get("vace_checkpoint"):
        backbone = {**backbone, "vace_checkpoint": str(files.vace)}
    model = HandModel.from_bundle(folder, bundle, backbone, stage_input(payload["hand_model"]), device)
    return {"model": model, "bundle": bundle, "bundle_sha256": payload["bundle_sha256"]}


def setup_assembler(payload: dict) -> dict:
    """An assembly worker: only the MANO pair (interpolation, drawing, motion files), no backbone."""
    from vidihand.hands.mano import load_hand_models

    configure_actor(payload)
    hand_models = load_hand_models(stage_input(payload["hand_model"]))
    return {
        "hand_models": hand_models,
        "faces": {side: model.faces for side, model in hand_models.items()},
        "bundle": payload["bundle"],
        "bundle_sha256": payload["bundle_sha256"],
    }


def _input_of(payload: dict):
    """(local path, what summaries name, InputInfo, intrinsics, their source, undistortion or None)
    of a payload's video."""
    from vidihand import inference as inf

    # an input on an object store is staged on this worker's node (the driver's copy is not here)
    path = stage_video(payload["source"]) if payload.get("source") else Path(payload["path"])
    info = inf.probe_input(path, payload["frames_fps"])
    k, k_source = inf.resolve_intrinsics(path, info.width, info.height, payload["intrinsics"], payload["hfov_deg"])
    undistort = inf.input_lens(path, k, info.width, info.height) if k_source == "sidecar" else None
    return path, payload.get("source") or str(path), info, k, k_source, undistort


def model_rate(bundle: dict, chosen) -> tuple[float, str]:
    """(the model's frame rate, where it came from: infer.fps | bundle | default)."""
    from vidihand.api import bundle_fps

    return (float(chosen), "infer.fps") if chosen else bundle_fps(bundle)


# The phases a chunk times (its record's `seconds`), summed per video into summary.json.
CHUNK_PHASES = ("read", "preprocess", "vace_context", "sampling", "features_copy", "decoder")


def infer_chunk(context: dict, payload: dict) -> dict:
    """One chunk of a video: stream its frames, run the model per window (a finished window's rows on
    disk are reused), and record the chunk (its windows, the source frames it owns and their times)."""
    from vidihand import inference as inf

    model, video, root = context["model"], payload["video"], location(payload["root"])
    path, _, info, k, _, undistort = _input_of(payload)
    seconds = dict.fromkeys(CHUNK_PHASES, 0.0)
    rate = model_rate(context["bundle"], payload["fps"])[0]
    seen = inf.ChunkFrames([], [], [])

    reused = set()  # windows whose rows were on disk (resumed: finished before a kill)

    def stored(w):
        part = layout.infer_window(root, video, w.start)
        keep = layout.infer_window_features(root, video, w.start) if payload["keep_features"] else None
        if part.exists():
            reused.add(w.start)
            return tables.read_parquet(part), keep
        return None, keep

    t0 = time.perf_counter()
    windows = []
    frames = lambda wanted: inf.iter_input(path, info, wanted, undistort)  # noqa: E731
    for w, rows in model.chunk_rows(
        frames, info, k, video, payload["start"], payload["stop"], rate, seen, seconds, stored
    ):
        if w.start not in reused:
            tables.write_table(rows, layout.infer_window(root, video, w.start))
        windows.append([w.start, w.keep_from, w.keep_to])
    spent = sum(v for key, v in seconds.items() if key != "read")
    seconds["read"] = time.perf_counter() - t0 - spent  # decoding and waiting on the stream
    record = {
        "start": payload["start"],
        "stop": payload["stop"],
        "windows": windows,
        "source": seen.source,
        "times": seen.times,
        "model": seen.model,
        "ended": seen.ended,
        "seconds": {key: round(v, 4) for key, v in seconds.items()},
    }
    art.atomic_write_text(layout.infer_chunk(root, video, payload["start"]), json.dumps(record))
    return {"frames": len(seen.source), "windows": len(windows)}


def chunk_records(root, video: str, starts: list[int]) -> list[dict]:
    """The finished chunks' records of a video, in order (a missing one is this stage's error)."""
    records = []
    for start in starts:
        path = layout.infer_chunk(root, video, start)
        if not path.exists():
            raise PipelineError(f"{video}: chunk from model frame {start} has no record {path}; rerun to redo it")
        records.append(json.loads(path.read_text()))
    return records


def infer_item(context: dict, payload: dict) -> dict:
    """One video, once its chunks are done: every source frame's rows (streamed, window by window),
    the overlay (the source decoded again, frame by frame), panels, motion files, summary."""
    import pyarrow.parquet as pq

    from vidihand import inference as inf
    from vidihand.api import iter_video_rows

    bundle = context["bundle"]
    seconds: dict = {}
    t0 = time.perf_counter()
    video, root = payload["video"], location(payload["root"])
    path, shown, info, k, k_source, undistort = _input_of(payload)
    if k_source == "default":
        log.warning(
            "%s: no intrinsics (no sidecar %s, infer.intrinsics or infer.hfov_deg); assuming a %.0f-degree "
            "horizontal field of view with a centred principal point",
            path,
            inf.sidecar_path(path).name,
            inf.DEFAULT_HFOV_DEG,
        )
    chunks = chunk_records(root, video, payload["chunks"])
    for key in CHUNK_PHASES:
        seconds[key] = sum(c["seconds"].get(key, 0.0) for c in chunks)
    windows = [w for c in chunks for w in c["windows"]]
    source = np.asarray([f for c in chunks for f in c["source"]], np.int64)
    times = np.asarray([t for c in chunks for t in c["times"]], np.float64)
    model = np.asarray([m for c in chunks for m in c["model"]], np.int64)
    n = len(source)
    if not np.array_equal(source, np.arange(n)):
        raise PipelineError(f"{video}: its chunk records do not cover frames 0…{n - 1} once; rerun with force=true")
    rate, rate_source = model_rate(bundle, payload["fps"])
    model_frames = int((model >= 0).sum())
    variable = info.kind == "video" and inf.is_variable_rate(times, info.fps)
    world_frame = None  # infer.camera_poses: world-frame columns and files (vidihand/motion/camera_poses.py)
    if payload.get("camera_poses"):
        from vidihand.motion.camera_poses import WorldFrame

        world_frame = WorldFrame(payload["camera_poses"])
    world = world_frame.coverage(source, times) if world_frame is not None else None
    meta = {
        "video": video,
        "path": shown,
        "kind": info.kind,
        "fps": info.fps,
        "variable_frame_rate": variable,
        "rotation_deg": 90 * info.rotation,
        "width": info.width,
        "height": info.height,
        "num_frames": n,
        "model_fps": rate,
        "model_fps_source": rate_source,
        "model_frames": model_frames,
        "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
        "intrinsics_source": k_source,
        # the camera every output refers to: the pinhole of `intrinsics`, the frames undistorted to it
        # from the sidecar's lens (its model and coefficients here), or the input's own pinhole
        "camera": {"model": "pinhole", "undistorted_from": undistort.lens.describe() if undistort else None},
        "bundle_sha256": context["bundle_sha256"],
        "conventions": bundle["conventions"],
        "windows": windows,
        **({"world": world} if world else {}),
    }
    out = layout.infer_video(root, video)
    t0 = time.perf_counter()
    parts = (tables.read_parquet(layout.infer_window(root, video, w[0])) for w in windows)  # one at a time
    storage, key = locate(out / layout.INFER_HANDS)
    with storage.atomic_write(key) as fh:
        writer = None
        for rows in iter_video_rows(parts, times, model, k, context["hand_models"]):
            if world_frame is not None:
                rows = world_frame.columns(rows)
            if writer is None:
                schema = rows.schema.with_metadata({b"vidihand": json.dumps(meta, sort_keys=True).encode()})
                writer = pq.ParquetWriter(fh, schema)
            writer.write_table(rows.replace_schema_metadata(schema.metadata))
        writer.close()
    seconds["assembly"] = time.perf_counter() - t0
    overlay = None
    # The overlay video and the panels are written as files (PyAV, PNG, rerun): into the output folder
    # on a disk, into node-local scratch uploaded whole on an object store; summary.json comes after.
    source_frames = inf.SourceFrames(path, info, n, undistort)
    with staged_output(out, replace=(layout.QUALITATIVE_DIR,)) as drawn:
        if payload["overlay"]:
            overlay = _write_overlay(
                context,
                (path, info, times, undistort),
                out / layout.INFER_HANDS,
                k,
                payload["score_threshold"],
                drawn / layout.INFER_OVERLAY,
                seconds,
            )
        hands = tables.read_parquet(out / layout.INFER_HANDS)  # ~19 KB a frame: the parameters, not the pixels
        clip = inf.VideoFrames(source_frames, times, info.fps, info.kind, info.rotation, variable)
        looked = _look(context, payload, video, clip, hands, k, drawn, seconds)
        from vidihand.motion import write_motion_files  # infer.formats: glb, bvh, npz, fbx beside hands.parquet

        world_files = world_frame.motion_files() if world_frame is not None else {}
        camera = {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": info.width, "height": info.height}
        write_motion_files(
            hands, camera, drawn, payload["formats"], context["hand_models"], payload["score_threshold"], **world_files
        )
    score = np.asarray(hands.column("score"), dtype=np.float64)
    sides = hands.column("side").to_pylist()
    window = int(bundle["segment"]["num_frames"])
    notes = []
    if rate_source == "default":
        notes.append(f"the bundle records no training frame rate; {rate:g} fps assumed (the paper decoder's)")
    if model_frames == n and n > 1 and info.fps < rate * 0.99:
        notes.append(f"the source ({info.fps:g} fps) is slower than the model's {rate:g} fps: every frame used as is")
    summary = {
        **{
            k2: meta[k2]
            for k2 in ("video", "path", "fps", "variable_frame_rate", "rotation_deg", "width", "height")
            + ("intrinsics", "intrinsics_source", "camera", "model_fps", "model_fps_source", "model_frames")
        },
        "frames": n,
        "windows": len(windows),
        "chunks": len(chunks),
        "window_length": window,
        "padded_frames": max(0, window - model_frames),
        "notes": notes,
        "score_threshold": payload["score_threshold"],
        "hand_fraction": {
            side: float(np.mean([s > payload["score_threshold"] for s, sd in zip(score, sides) if sd == side]))
            for side in ("left", "right")
        },
        "seconds": {k2: round(v, 4) for k2, v in seconds.items()},
        "overlay_codec": overlay and overlay["codec"],
        "overlay_size": overlay and overlay["size"],
        "bundle_sha256": context["bundle_sha256"],
        **({"world": world} if world else {}),
        **looked,
    }
    art.atomic_write_text(out / layout.INFER_SUMMARY, json.dumps(summary, indent=1, sort_keys=True))
    info_done = {"frames": n, "looked": _looked(payload["looking"]), "formats": sorted(payload["formats"])}
    record_done(payload, root, payload["item_id"], art.file_sha256(out / layout.INFER_HANDS), info_done)
    warnings = []
    if k_source == "default":
        warnings.append(f"no intrinsics given; assumed a {inf.DEFAULT_HFOV_DEG:.0f}-degree horizontal field of view")
    if overlay and overlay["codec"] != "h264":
        warnings.append(f"no libx264 in this PyAV build: {layout.INFER_OVERLAY} is {overlay['codec']}, not H.264")
    warning = "; ".join(warnings + notes) or None
    return {"frames": n, "windows": len(windows), "warning": warning}


def _look(context, payload, video, clip, hands: pa.Table, k, out: Path, seconds: dict) -> dict:
    """The video's qualitative panels and 3D recording, as `infer.qualitative` / `infer.recording` ask
    (docs/infer.md, "Looking at the hands"); returns what summary.json lists about them."""
    from vidihand.evaluation import frame_choice, inspection
    from vidihand.evaluation.qualitative import contact_sheet, write_png

    looking, threshold = payload["looking"], payload["score_threshold"]
    K = (k.fx, k.fy, k.cx, k.cy)
    body: dict = {}
    t0 = time.perf_counter()
    folder = out / layout.QUALITATIVE_DIR
    for old in folder.glob("*.png") if folder.exists() else []:
        old.unlink()  # panels of an earlier choice of frames
    if looking["count"] or looking["frames"]:
        n = len(clip.frames)
        chosen = inspection.video_frames(hands, n, looking["count"], looking["frames"], threshold)
        images = inspection.video_panels(
            video,
            clip.frames,
            K,
            hands,
            context["faces"],
            chosen,
            threshold,
            inspection.OURS,
            given=bool(looking["frames"]),
            cell_height=looking["cell_height"],
        )
        panels, files = [], []
        for index, (frame, image) in enumerate(zip(chosen, images)):
            path = layout.qualitative_panel(out, index + 1, video, frame)
            write_png(path, image)
            panels.append(image)
            files.append(path.relative_to(out).as_posix())
        if panels:
            write_png(folder / layout.CONTACT_SHEET, contact_sheet(panels))
        rule = "infer.qualitative.frames" if looking["frames"] else frame_choice.VIDEO_RULE
        body["qualitative"] = {"frames": chosen, "files": files, "rule": rule}
        if panels:
            body["qualitative"]["contact_sheet"] = f"{layout.QUALITATIVE_DIR}/{layout.CONTACT_SHEET}"
    seconds["qualitative"] = time.perf_counter() - t0
    if looking["recording"]:
        from vidihand.evaluation.recording import write_recording

        t0 = time.perf_counter()
        segment = inspection.video_recording(video, clip.frames, clip.times, K, hands, inspection.OURS)
        recording_id = art.stable_hash({"video": video, "bundle": context["bundle_sha256"]})[:32]
        written = write_recording(out / layout.RECORDING_FILE, [segment], context["faces"], threshold, recording_id)
        body["recording"] = {"file": layout.RECORDING_FILE, **written}
        seconds["recording"] = time.perf_counter() - t0
    return body


def _write_overlay(context, source, hands_path: Path, k, threshold: float, out: Path, seconds: dict) -> dict:
    """overlay.mp4: the original frames (decoded again, one at a time) at their original times and
    size, with the hands scoring above the threshold drawn (mesh and skeleton, one colour per side);
    hands.parquet is read a row group at a time beside them. Returns the codec and the written
    size (odd sizes gain a pixel: `OverlayWriter`)."""
    import pyarrow.parquet as pq

    from vidihand import inference as inf

    def shown_by_frame():  # (frame, [(side, vertices, joints3d) above the threshold]) in frame order
        columns = ["frame", "side", "score", "vertices", "joints3d"]
        current, hands = 0, []
        storage, key = locate(hands_path)
        for batch in storage.read_with(key, pq.ParquetFile).iter_batches(columns=columns):
            table = pa.Table.from_batches([batch])
            frame, score = np.asarray(table.column("frame"), np.int64), np.asarray(table.column("score"), np.float64)
            sides = table.column("side").to_pylist()
            vertices, joints = tables.hand_array(table, "vertices"), tables.hand_array(table, "joints3d")
            for i in range(len(frame)):
                while frame[i] > current:
                    yield current, hands
                    current, hands = current + 1, []
                if score[i] > threshold:
                    hands.append((sides[i], vertices[i], joints[i]))
        yield current, hands

    path, info, times, undistort = source  # the input, its InputInfo, every frame's time, its undistortion
    render = encode = decode = 0.0
    writer = inf.OverlayWriter(out, info.fps, info.width, info.height)
    try:
        frames, t0 = zip(inf.iter_input(path, info, None, undistort), shown_by_frame()), time.perf_counter()
        for (i, frame, _), (_, hands) in frames:
            decode += time.perf_counter() - t0  # the second decode of the source (and reading the rows)
            t0 = time.perf_counter()
            drawn = inf.overlay_frame(frame, hands, context["faces"], k)
            t1 = time.perf_counter()
            writer.write(drawn, float(times[i]))
            render, encode = render + t1 - t0, encode + time.perf_counter() - t1
            t0 = time.perf_counter()
    except BaseException:
        writer.close(keep=False)
        raise
    t1 = time.perf_counter()
    writer.close()
    encode += time.perf_counter() - t1
    seconds["overlay_decode"], seconds["overlay_render"], seconds["overlay_encode"] = decode, render, encode
    return {"codec": writer.name, "size": list(writer.size)}


register(InferStage())
