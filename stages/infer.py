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
from cache_schema import segments as seg
from cache_schema.storage import locate, location, on_object_store, stage_input, staged_output
from pipeline.actor_setup import actor_resources, configure_actor
from pipeline.context import RunContext
from pipeline.identity import backbone_identity, hand_model_hash
from pipeline.stage import ItemizedStage, PipelineError, Plan, WorkItem, record_done, register
from stages.common import group_values, hand_model_folder, hand_model_source, looking_settings, viewer_problem

log = logging.getLogger("pipeline.infer")

# Columns `infer` adds to the `hands` schema (cache_schema/tables.py) in its hands.parquet.
EXTRA_COLUMNS = {"transl": 3, "joints2d": 42, "global_orient_aa": 3, "hand_pose_aa": 45}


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
        }
        if s.camera_poses is not None:  # only when set: outputs made before the setting keep their provenance
            provenance["camera_poses"] = s.camera_poses
        data = {"bundle": bundle, "folder": folder, "looking": _looking(self.settings(ctx))}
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
        done, wanted = (record.get("info") or {}).get("looked") or {}, _looked(plan.data["looking"])
        recorded = bool(done.get("recording")) or not wanted["recording"]
        return done.get("qualitative") == wanted["qualitative"] and recorded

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
            "backbone": self._backbone_config(ctx, folder, bundle),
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
        """As every itemized stage, but the bar counts frames (all videos'), advanced per finished window."""
        window = int(plan.data["bundle"]["segment"]["num_frames"])
        progress = FrameProgress(plan.root, {it.item_id: count_frames(Path(it.payload["path"])) for it in todo}, window)
        return super()._execute(ctx, plan, todo, _WithProgress(runtime, progress))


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
    The totals come from the headers, so a file whose header overstates its length ends short of 100 %."""

    unit = "frame"

    def __init__(self, root: Path, frames: dict[str, int], window: int):
        from vidihand.inference import plan_windows

        self.root, self.total = location(root), sum(frames.values())
        self.kept = {  # video -> {window file name: frames it keeps}
            video: {
                layout.infer_window(root, video, w.start).name: w.keep_to - w.keep_from for w in plan_windows(n, window)
            }
            for video, n in frames.items()
            if n > 0
        }
        self.done: dict[str, int] = {}  # video -> frames of its windows found so far
        self.complete: set[str] = set()

    def poll(self) -> int:
        for video, kept in self.kept.items():
            if video in self.complete:
                continue
            folder = layout.infer_window(self.root, video, 0).parent
            try:  # one scandir, or one listing on an object store
                if isinstance(folder, Path):
                    names = {e.name for e in os.scandir(folder)}
                else:
                    names = {p.name for p in folder.iterdir()}
            except FileNotFoundError:
                continue
            self.done[video] = sum(frames for name, frames in kept.items() if name in names)
            if all(name in names for name in kept):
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
    import torch
    from safetensors.torch import load_file

    from vidihand.backbone import build_backbone
    from vidihand.decoder import DecoderConfig, HandDecoder
    from vidihand.hands.mano import load_hand_models

    device = configure_actor(payload)
    bundle = payload["bundle"]
    files = bundle_format.bundle_files(stage_input(payload["bundle_folder"]), bundle)  # on a store: this node's copy
    if on_object_store(payload["bundle_folder"]) and payload["backbone"].get("vace_checkpoint"):
        payload = {**payload, "backbone": {**payload["backbone"], "vace_checkpoint": str(files.vace)}}
    hand_models = load_hand_models(stage_input(payload["hand_model"]))
    decoder = HandDecoder(DecoderConfig.from_dict(bundle["decoder"]), hand_models)
    decoder.load_state_dict(load_file(str(files.decoder)))
    return {
        "backbone": build_backbone(payload["backbone"], device=device),
        "decoder": decoder.to(device).eval(),
        "faces": {side: model.faces for side, model in hand_models.items()},
        "hand_models": hand_models,
        "device": torch.device(device),
        "prompt": load_file(str(files.prompt))["prompt_embeds"],
        "bundle": bundle,
        "bundle_sha256": payload["bundle_sha256"],
    }


def infer_item(context: dict, payload: dict) -> dict:
    """One video: read, window, extract → decode per window (resumable), assemble, summarise."""
    from vidihand import inference as inf
    from vidihand.sources import preprocess as pre

    bundle = context["bundle"]
    # Phases (s): the VACE context (VAE-encoding each window's control video) and the sampling to the
    # tap are timed inside the backbone; features_copy is the fp16 cast (and the keep_features write).
    seconds = dict.fromkeys(
        ("read", "preprocess", "vace_context", "sampling", "features_copy", "decoder", "assembly"), 0.0
    )
    t0 = time.perf_counter()
    video, root = payload["video"], location(payload["root"])
    # an input on an object store is staged on this worker's node (the driver's copy is not here)
    path = stage_video(payload["source"]) if payload.get("source") else Path(payload["path"])
    shown = payload.get("source") or str(path)  # what summary.json and the table's metadata name
    clip = inf.read_input(path, payload["frames_fps"])
    n, height, width = clip.frames.shape[:3]
    k, k_source = inf.resolve_intrinsics(path, width, height, payload["intrinsics"], payload["hfov_deg"])
    if k_source == "default":
        log.warning(
            "%s: no intrinsics (no sidecar %s, infer.intrinsics or infer.hfov_deg); assuming a %.0f-degree "
            "horizontal field of view with a centred principal point",
            path,
            inf.sidecar_path(path).name,
            inf.DEFAULT_HFOV_DEG,
        )
    seconds["read"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    prep = bundle["preprocess"]
    geo = pre.frame_geometry(width, height, int(prep["height"]), int(prep.get("pad_multiple", 16)))
    k_pad = pre.preprocess_intrinsics(k, geo)
    frames = np.stack([pre.preprocess_frame(f, geo) for f in clip.frames])
    seconds["preprocess"] = time.perf_counter() - t0

    windows = inf.plan_windows(n, int(bundle["segment"]["num_frames"]))
    parts = []
    for w in windows:
        part_path = layout.infer_window(root, video, w.start)
        if part_path.exists():  # resumed: this window finished before a kill
            parts.append(tables.read_parquet(part_path))
            continue
        keep = layout.infer_window_features(root, video, w.start) if payload["keep_features"] else None
        table = _predict_window(context, inf.window_frames(frames, w), w, video, k_pad, geo, seconds, keep)
        tables.write_table(table, part_path)
        parts.append(table)

    t0 = time.perf_counter()
    hands = _assemble(pa.concat_tables(parts), clip.times, k)
    world_files, world = {}, None  # infer.camera_poses: world-frame columns and files (vidihand/motion/camera_poses.py)
    if payload.get("camera_poses"):
        from vidihand.motion.camera_poses import world_frame

        hands, world_files, world = world_frame(hands, payload["camera_poses"])
    meta = {
        "video": video,
        "path": shown,
        "kind": clip.kind,
        "fps": clip.fps,
        "variable_frame_rate": clip.variable_rate,
        "rotation_deg": 90 * clip.rotation,
        "width": width,
        "height": height,
        "num_frames": n,
        "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
        "intrinsics_source": k_source,
        "bundle_sha256": context["bundle_sha256"],
        "conventions": bundle["conventions"],
        "windows": [[w.start, w.keep_from, w.keep_to] for w in windows],
        **({"world": world} if world else {}),
    }
    hands = hands.replace_schema_metadata({b"vidihand": json.dumps(meta, sort_keys=True).encode()})
    out = layout.infer_video(root, video)
    tables.write_table(hands, out / layout.INFER_HANDS)
    seconds["assembly"] = time.perf_counter() - t0
    overlay = None
    # The overlay video and the panels are written as files (PyAV, PNG, rerun): into the output folder
    # on a disk, into node-local scratch uploaded whole on an object store; summary.json comes after.
    with staged_output(out, replace=(layout.QUALITATIVE_DIR,)) as drawn:
        if payload["overlay"]:
            overlay = _write_overlay(
                context, clip, hands, k, payload["score_threshold"], drawn / layout.INFER_OVERLAY, seconds
            )
        looked = _look(context, payload, video, clip, hands, k, drawn, seconds)
        from vidihand.motion import write_motion_files  # infer.formats: glb, bvh, npz, fbx beside hands.parquet

        camera = {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": width, "height": height}
        write_motion_files(
            hands, camera, drawn, payload["formats"], context["hand_models"], payload["score_threshold"], **world_files
        )
    score = np.asarray(hands.column("score"), dtype=np.float64)
    sides = hands.column("side").to_pylist()
    summary = {
        **{
            k2: meta[k2]
            for k2 in ("video", "path", "fps", "variable_frame_rate", "rotation_deg", "width", "height")
            + ("intrinsics", "intrinsics_source")
        },
        "frames": n,
        "windows": len(windows),
        "window_length": int(bundle["segment"]["num_frames"]),
        "padded_frames": max(0, int(bundle["segment"]["num_frames"]) - n),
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
    info = {"frames": n, "looked": _looked(payload["looking"])}
    record_done(payload, root, payload["item_id"], art.file_sha256(out / layout.INFER_HANDS), info)
    warnings = []
    if k_source == "default":
        warnings.append(f"no intrinsics given; assumed a {inf.DEFAULT_HFOV_DEG:.0f}-degree horizontal field of view")
    if overlay and overlay["codec"] != "h264":
        warnings.append(f"no libx264 in this PyAV build: {layout.INFER_OVERLAY} is {overlay['codec']}, not H.264")
    warning = "; ".join(warnings) or None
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


def _predict_window(context, frames, w, video, k_pad, geo, seconds, keep: Path | None = None) -> pa.Table:
    """Features of one window in memory → decoder → the kept frames' rows (frame = original index).
    With `keep`, the features are also saved there (`infer.keep_features=true`)."""
    import torch

    from vidihand import inference as inf

    bundle = context["bundle"]
    sampler = {k: v for k, v in bundle["sampler"].items() if k != "schedule"}
    sid = seg.segment_id("video", video, w.start)  # the id decode gives this window: the same noise seed
    activations = context["backbone"].extract_segment(
        frames, sid, context["prompt"], [bundle["tap"]], sampler=sampler, timings=seconds
    )
    t0 = time.perf_counter()
    # As the cache stores them (then read back as float32): streamed and cached features decode alike.
    from vidihand.backbone.cast import from_cache_array, to_cache_array

    dtype = bundle.get("features_dtype") or "float32"
    array = to_cache_array(activations[bundle["tap"]], dtype)  # bfloat16: its uint16 bits, as cached
    if keep is not None:
        storage, key = locate(keep)
        with storage.atomic_write(key) as fh:  # the same .npy bytes: a file renamed in, or one PUT
            np.save(fh, array)
    seconds["features_copy"] += time.perf_counter() - t0
    t0 = time.perf_counter()
    device = context["device"]
    x = from_cache_array(array, dtype).float()[None].to(device)
    k = torch.tensor([[k_pad.fx, k_pad.fy, k_pad.cx, k_pad.cy]], dtype=torch.float32, device=device)
    size = torch.tensor([[geo.width, geo.height]], dtype=torch.float32, device=device)
    with torch.no_grad():
        out = context["decoder"](x, k, w.length, image_size=size)
    table = inf.decoder_hands(out, video, range(w.keep_from - w.start, w.keep_to - w.start), first_frame=w.start)
    seconds["decoder"] += time.perf_counter() - t0
    return table


def _write_overlay(context, clip, hands: pa.Table, k, threshold: float, path: Path, seconds: dict) -> dict:
    """overlay.mp4: the original frames at their original times and size, with the hands scoring
    above the threshold drawn (mesh and skeleton, one colour per side). Returns the codec and the
    written size (odd sizes gain a pixel: `OverlayWriter`)."""
    from vidihand import inference as inf

    frame_idx = np.asarray(hands.column("frame"), dtype=np.int64)
    score = np.asarray(hands.column("score"), dtype=np.float64)
    sides = hands.column("side").to_pylist()
    vertices, joints = tables.hand_array(hands, "vertices"), tables.hand_array(hands, "joints3d")
    shown: dict[int, list] = {}
    for i in np.flatnonzero(score > threshold):
        shown.setdefault(int(frame_idx[i]), []).append((sides[i], vertices[i], joints[i]))
    n, height, width = clip.frames.shape[:3]
    render = encode = 0.0
    writer = inf.OverlayWriter(path, clip.fps, width, height)
    try:
        for i in range(n):
            t0 = time.perf_counter()
            drawn = inf.overlay_frame(clip.frames[i], shown.get(i, []), context["faces"], k)
            t1 = time.perf_counter()
            writer.write(drawn, float(clip.times[i]))
            render, encode = render + t1 - t0, encode + time.perf_counter() - t1
    except BaseException:
        writer.close(keep=False)
        raise
    t1 = time.perf_counter()
    writer.close()
    encode += time.perf_counter() - t1
    seconds["overlay_render"], seconds["overlay_encode"] = render, encode
    return {"codec": writer.name, "size": list(writer.size)}


def _fixed(values: np.ndarray, length: int) -> pa.Array:
    flat = pa.array(np.ascontiguousarray(values, dtype=np.float32).reshape(-1), pa.float32())
    return pa.FixedSizeListArray.from_arrays(flat, length)


def _assemble(hands: pa.Table, times: np.ndarray, k) -> pa.Table:
    """The `hands` columns, then time_s, transl (camera-frame wrist, m), joints2d (original pixels)
    and the rotations as axis-angle (MANO's own parameterisation)."""
    import torch

    from vidihand import inference as inf
    from vidihand.hands.geometry import matrix_to_axis_angle

    hands = tables.conform(hands, tables.HANDS_SCHEMA, "infer", "hands")
    frame = np.asarray(hands.column("frame"), dtype=np.int64)
    joints = tables.hand_array(hands, "joints3d")  # [N, 21, 3]
    go = torch.from_numpy(tables.hand_array(hands, "global_orient"))
    hp = torch.from_numpy(tables.hand_array(hands, "hand_pose"))
    hands = hands.append_column(pa.field("time_s", pa.float64(), nullable=False), pa.array(times[frame], pa.float64()))
    extra = {
        "transl": joints[:, 0],
        "joints2d": inf.project(joints, k),
        "global_orient_aa": matrix_to_axis_angle(go).numpy(),
        "hand_pose_aa": matrix_to_axis_angle(hp).numpy(),
    }
    for name, length in EXTRA_COLUMNS.items():
        hands = hands.append_column(pa.field(name, pa.list_(pa.float32(), length)), _fixed(extra[name], length))
    return hands


register(InferStage())
