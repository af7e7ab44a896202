"""`decode`: dataset source → segment store (docs/architecture.md §2).

One work item per sequence, or per range of `decode.max_segments_per_item` segments for long
ones. A worker reads its frames from the source, resizes and pads them, writes each segment
into its own shard, writes its rows of the `cameras`, `hands`, `camera_poses` and index tables, and
writes its completion record last. Rows in the frame arrays are assigned here, at planning time.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa

from cache_schema import artifact as art
from cache_schema import codecs, layout, tables
from cache_schema import segments as seg
from cache_schema.sharding import RowItem, allocate_rows
from cache_schema.storage import ObjectPath, location, object_sha256, on_object_store, stage_input, stage_tree
from pipeline.context import RunContext
from pipeline.identity import hand_model_hash
from pipeline.runtime import resolve
from pipeline.settings import dataset_parts
from pipeline.stage import ItemizedStage, PipelineError, Plan, WorkItem, record_done, register
from stages.common import group_values, hand_model_folder
from vidihand.sources import preprocess as pre
from vidihand.sources.base import SequenceInfo, Source, SourceError

log = logging.getLogger("pipeline.decode")

# Keys of a source's kwargs that name where data lives: left out of provenance so that an
# artifact moved or copied elsewhere is still recognised (docs/architecture.md §2).
PATH_KEYS = {"root", "inputs", "path", "paths", "hand_model_path"}


def _root_key(cfg: dict, prefix: str, name: str, ds: dict) -> tuple[str, str]:
    """The key a user sets for this dataset's root (`paths.datasets.NAME`, conf/paths/default.yaml;
    `PREFIX.root` for a dataset config of one's own), and the dataset's name."""
    dataset = ds.get("name", name)
    known = (cfg.get("paths") or {}).get("datasets") or {}
    return (f"paths.datasets.{dataset}" if dataset in known else f"{prefix}.root"), dataset


def build_source(dataset_cfg: dict) -> Source:
    cls = resolve(dataset_cfg["source"])
    return cls(**_staged_kwargs(dict(dataset_cfg.get("kwargs") or {})))


def _staged_kwargs(kwargs: dict) -> dict:
    """A dataset's `root` is passed as it is, a URL included: the source lists it with list requests
    and reads each sequence's objects item by item (cache_schema/storage/inputs.py). The MANO pair
    (`hand_model_path`) on a store is this node's copy (`storage.stage_tree`: staged once per node,
    reused while its objects keep their ETags). The other path options that name an object-store
    location are replaced by a node-local copy (`storage.stage_input`, bounded by
    VIDIHAND_STAGE_LIMIT_GB). Local paths are passed as they are."""
    out = dict(kwargs)
    for key in PATH_KEYS & set(kwargs) - {"root"}:
        value = kwargs[key]
        if isinstance(value, str) and on_object_store(value):
            out[key] = str(stage_tree(value) if key == "hand_model_path" else stage_input(value))
        elif isinstance(value, list):
            out[key] = [str(stage_input(v)) if isinstance(v, str) and on_object_store(v) else v for v in value]
    return out


def _plain_kwargs(dataset_cfg: dict) -> dict:
    return {k: v for k, v in (dataset_cfg.get("kwargs") or {}).items() if k not in PATH_KEYS}


@dataclasses.dataclass(frozen=True)
class DecodeSettings:
    """conf/stages/decode.yaml, read once per plan (`stage_group`: a missing key is named)."""

    max_segments_per_item: int  # k = 1: most segments of one item
    input_hash: str  # sample | full (input_identity)
    num_cpus: float  # per task; the worker's OpenCV threads
    codec: dict | str | None  # None: the dataset's storage.frames (frames_codec)
    shard_segments: int | None  # None: the dataset's storage.shard_segments, else 1 (shard_segments)

    @classmethod
    def from_config(cls, cfg: dict) -> DecodeSettings:
        v = group_values(cls, cfg, "decode")
        return cls(**v | {"max_segments_per_item": int(v["max_segments_per_item"]), "input_hash": str(v["input_hash"])})


class DecodeStage(ItemizedStage):
    object_store = True  # its data files go through cache_schema/storage/ (docs/object_storage.md)
    name = "decode"
    upstream = ()
    description = "decode videos/datasets into the segment store"
    work_fn = "stages.decode:decode_item"

    def config_problems(self, ctx: RunContext, running: frozenset[str]) -> list[str]:
        """Segment lengths the VAE cannot take and dataset roots nobody set (`paths.datasets.NAME`):
        known before any stage runs."""
        found = []
        for prefix, name, ds in dataset_parts(ctx.cfg):
            try:
                pre.check_segment_length(int(ds["segment"]["num_frames"]))
            except (ValueError, TypeError, KeyError) as exc:
                found.append(f"{prefix}.segment.num_frames: {exc}")
            if "root" in ds and ds.get("source") and not ds.get("root"):
                key, dataset = _root_key(ctx.cfg, prefix, name, ds)
                found.append(f"{key} is not set: give the folder of the {dataset} release, e.g. {key}=/data/{dataset}")
        return found

    def input_problems(self, ctx: RunContext, running: frozenset[str]) -> list[str]:
        """Dataset roots that do not exist or lack their release's layout (each source's
        `layout_problems`: a few `stat`s), so that a wrong root is one line before any stage runs,
        not a failure hours into a run."""
        found = []
        for prefix, name, ds in dataset_parts(ctx.cfg):
            if not ds.get("root") or not ds.get("source"):
                continue  # unset: config_problems says so; no root (synthetic, your footage): nothing to check
            key, dataset = _root_key(ctx.cfg, prefix, name, ds)
            try:
                cls = resolve(ds["source"])
            except (ImportError, AttributeError, ValueError) as exc:
                found.append(f"{prefix}.source={ds['source']}: cannot be imported ({exc})")
                continue
            for problem in cls.layout_problems(dict(ds.get("kwargs") or {})):
                found.append(f"{key}={ds['root']}: {problem}; point {key} at the {dataset} release")
        return found

    def plan(self, ctx: RunContext) -> Plan:
        s = DecodeSettings.from_config(ctx.cfg)
        shard = shard_segments(s.shard_segments, ctx.cfg["dataset"])
        parts = {name: ds for _, name, ds in dataset_parts(ctx.cfg)}
        hand_model = None
        if any(part.get("needs_hand_model") for part in parts.values()):
            hand_model = hand_model_hash(hand_model_folder(ctx.cfg))
        items: list[WorkItem] = []
        grids: dict[str, int] = {}  # shared row counters: parts of one shape share a grid array
        root = ctx.layout.segments
        provenance = {
            "schema": layout.SEGMENTS.name,
            "version": layout.SEGMENTS.version,
            "hand_model_sha256": hand_model,
            # Videos are decoded and converted to RGB by PyAV (vidihand/sources/video.py); stores an
            # OpenCV reader made (pixels ±1 apart) are another provenance: rebuilt with force=true.
            "video_reader": "pyav",
            "parts": {},
        }
        codec = frames_codec(s.codec, ctx.cfg["dataset"])
        if not codecs.is_lossless(codec):  # absent when lossless: stores made before codecs stay valid
            provenance["codec"] = codec
        if shard > 1:  # the row layout (rows aligned to shards, holes after short items); absent for 1
            provenance["shard_segments"] = shard
        for name, ds in parts.items():
            part_items, infos = self._plan_part(s, ds, root, grids, shard)
            items += part_items
            provenance["parts"][name] = {
                "source": ds["source"],
                "kwargs": _plain_kwargs(ds),
                "segment": ds["segment"],
                "preprocess": ds["preprocess"],
                "sequences": [(i.sequence, i.split, i.num_frames, i.width, i.height, i.problem) for i in infos],
            }
            if any(i.frame_offset for i in infos):  # it numbers start_frame and ids; absent where all are 0
                provenance["parts"][name]["frame_offsets"] = {i.sequence: i.frame_offset for i in infos}
        meta = {"grids": grids, "codec": codec, "shard_segments": shard}
        return Plan(root, layout.SEGMENTS, provenance, items, meta=meta)

    def _plan_part(self, s: DecodeSettings, ds: dict, root: Path, grids: dict[str, int], shard: int):
        """Work items of one dataset; their rows continue the shared per-grid counters `grids` (updated).

        Which rows each item writes is `cache_schema.sharding.allocate_rows`: runs of at most
        `decode.max_segments_per_item` segments (`shard` = 1), or one item per shard of `shard` rows with short
        sequences of one grid grouped (EgoDex's are 1-2 segments long)."""
        num_frames = int(ds["segment"]["num_frames"])
        try:
            pre.check_segment_length(num_frames)
        except ValueError as exc:
            raise PipelineError(f"dataset.segment: {exc}") from None
        height = int(ds["preprocess"]["height"])
        pad = int(ds["preprocess"].get("pad_multiple", 16))
        try:
            infos = build_source(ds).sequences()
        except SourceError as exc:
            raise PipelineError(str(exc)) from None
        full_hash = s.input_hash == "full"
        bases, sequences = [], []  # per sequence: its payload's common part; (grid, whole segments)
        for info in infos:
            base = {
                "dataset": ds,
                "info": dataclasses.asdict(info),
                "input_identity": input_identity(info.extra.get("path"), full=full_hash),
                "root": str(root),
                "num_cpus": s.num_cpus,
                "num_frames": num_frames,
                "height": height,
                "pad_multiple": pad,
            }
            count = info.num_frames // num_frames if not info.problem else 0
            if not info.problem and count == 0:
                base["info"]["problem"] = (
                    f"{info.extra.get('path', info.sequence)}: has {info.num_frames} frame(s), fewer than one "
                    f"segment of {num_frames}; lower dataset.segment.num_frames or drop this input"
                )
            grid = ""
            if count:
                geo = pre.frame_geometry(info.width, info.height, height, pad)
                grid = seg.grid_name(num_frames, geo.padded_height, geo.padded_width)
            bases.append(base)
            sequences.append((grid, count))
        allocated, counters = allocate_rows(sequences, shard, s.max_segments_per_item, grids)
        grids.update(counters)
        return [_work_item(item, bases, shard, num_frames) for item in allocated], infos

    def prepare(self, ctx: RunContext, plan: Plan) -> None:
        seg.SegmentStore(plan.root).create_arrays(plan.meta["grids"], plan.meta["codec"], plan.meta["shard_segments"])

    def fresh(self, plan: Plan, item: WorkItem, record: dict) -> bool:
        """Whether the item's input is the one its record was made from (replaced footage is redone)."""
        info = record.get("info", {})
        # A grouped item with a failed sequence is done only in part: not fresh, redone on rerun.
        return not info.get("failed") and info.get("input_identity") == item.payload.get("input_identity")

    def verify(self, plan: Plan, item: WorkItem, record: dict) -> bool:
        if not self.fresh(plan, item, record):
            log.warning("decode: %s: its input changed since it was decoded; redoing it", item.item_id)
            return False
        return item_checksum(seg.SegmentStore(plan.root), item.item_id, record["info"]) == record["checksum"]

    def finalize(self, ctx: RunContext, plan: Plan, complete: list[WorkItem]) -> None:
        seg.SegmentStore(plan.root).finalize([_stem(it.item_id) for it in complete])


def _work_item(item: RowItem, bases: list[dict], shard: int, num_frames: int) -> WorkItem:
    """The decode item of one allocation (cache_schema/sharding.py: allocate_rows): a sequence's
    run of segments (k = 1), one shard's members (k > 1), or a sequence without a whole segment."""
    first = item.runs[0]
    base = bases[first.sequence]
    info = base["info"]
    item_id = f"{info['dataset']}/{info['sequence']}:{first.first * num_frames:06d}"
    if not item.grid:
        return WorkItem(item_id, dict(base, grid="", rows=[], first_segment=0))
    if shard == 1:
        return WorkItem(item_id, dict(base, grid=item.grid, rows=list(first.rows), first_segment=first.first))
    if len(item.runs) > 1:
        item_id += f"..{bases[item.runs[-1].sequence]['info']['sequence']}"
    members = [
        {
            "info": bases[run.sequence]["info"],
            "input_identity": bases[run.sequence]["input_identity"],
            "first_segment": run.first,
            "rows": list(run.rows),
        }
        for run in item.runs
    ]
    common = {k: v for k, v in base.items() if k not in ("info", "input_identity")}
    payload = dict(common, grid=item.grid, rows=[r for run in item.runs for r in run.rows], members=members)
    payload["input_identity"] = [m["input_identity"] for m in members]
    return WorkItem(item_id, payload)


def shard_segments(value: int | None, dataset_cfg: dict) -> int:
    """`decode.shard_segments` (k), else the dataset's `storage.shard_segments`, else 1: how many
    segments one shard file of frames.zarr holds (and one decode item at most)."""
    if value is None:
        value = ((dataset_cfg or {}).get("storage") or {}).get("shard_segments", 1)
    value = int(value)
    if value < 1:
        raise PipelineError(f"decode.shard_segments={value} must be at least 1")
    return value


def frames_codec(value, dataset_cfg: dict) -> dict:
    """`decode.codec`, else the dataset's `storage.frames` default (cache_schema/codecs.py)."""
    try:
        return codecs.resolve(value, dataset_cfg, "frames", "decode.codec")
    except codecs.CodecError as exc:
        raise PipelineError(str(exc)) from None


SAMPLE_BYTES = 1 << 20  # hashed from the start, the middle and the end of each input file
FULL_HASH_BLOCK = 4 << 20


def input_identity(path: str | None, full: bool = False) -> str | None:
    """What tells replaced footage of the same size and length apart: the size and mtime of the
    input file (of every file of a folder of frames) and a hash of a bounded sample (start, middle
    and end; of the first and last file of a folder) or, with `full` (`decode.input_hash=full`),
    of every byte of every file. None without a path. The two never compare equal, so switching
    `decode.input_hash` redoes each item once."""
    if not path:
        return None
    if on_object_store(path):
        return _object_identity(location(path), full)
    root = Path(path)
    try:
        files = sorted(p for p in root.iterdir() if p.is_file()) if root.is_dir() else [root]
        h = hashlib.sha256(b"full\0" if full else b"")
        for file in files:
            stat = file.stat()
            h.update(f"{file.name}\0{stat.st_size}\0{stat.st_mtime_ns}\0".encode())
            if full:
                with open(file, "rb") as fh:
                    while block := fh.read(FULL_HASH_BLOCK):
                        h.update(block)
            elif file is files[0] or file is files[-1] or len(files) == 1:
                with open(file, "rb") as fh:
                    for offset in sorted(
                        {0, max(0, stat.st_size // 2 - SAMPLE_BYTES // 2), max(0, stat.st_size - SAMPLE_BYTES)}
                    ):
                        fh.seek(offset)
                        h.update(fh.read(SAMPLE_BYTES))
        return h.hexdigest()
    except OSError:  # unreadable: the item fails on its own when it runs
        return None


def _stem(item_id: str) -> str:
    return art.item_filename(item_id)[: -len(".json")]


def item_checksum(store: seg.SegmentStore, item_id: str, info: dict) -> str:
    """Recompute what an item's completion record promises, from what is on disk."""
    try:
        parts = [seg.frames_checksum(store.read_segment(info["grid"], row)) for row in info["rows"]]
        parts.append(store.item_checksum(_stem(item_id)))
    except Exception:  # missing or damaged data: the record does not hold
        return ""
    return art.stable_hash(parts)


# --------------------------------------------------------------------------- worker side


def _object_identity(loc: ObjectPath, full: bool) -> str | None:
    """`input_identity` of an input on an object store: each object's name, size and ETag (one HEAD,
    or one listing for a folder of frames; the ETag changes with the bytes, so no sample is read),
    and with `full` the SHA-256 of every object, by ranged reads."""
    try:
        single = loc.storage.stat(loc.key)
        listing = {loc.name: single} if single is not None else {rel: st for rel, st in loc.rglob_files().items()}
        if not listing:
            return None
        h = hashlib.sha256(b"full\0object\0" if full else b"object\0")
        for rel, st in sorted(listing.items()):
            h.update(f"{rel}\0{st.size}\0{st.version}\0".encode())
            if full:
                h.update(object_sha256(loc if single is not None else loc / rel).encode())
        return h.hexdigest()
    except OSError:  # unreadable: the item fails on its own when it runs
        return None


def decode_item(payload: dict) -> dict:
    """One work item: a run of one sequence's segments, or (shard_segments > 1) one shard's worth of
    consecutive sequences, written in one zarr write. Tables, then the completion record, last."""
    batched = "members" in payload
    members = payload["members"] if batched else [payload]
    if not batched and payload["info"]["problem"]:
        raise SourceError(payload["info"]["problem"])
    source = build_source(payload["dataset"])
    store = seg.SegmentStore(payload["root"])
    num_frames = payload["num_frames"]
    # One OpenCV thread per Ray CPU: parallelism comes from running items side by side.
    cv2.setNumThreads(max(1, int(payload.get("num_cpus", 1))))

    ids, rows, checksums, cameras, hands, poses, warnings, failed = [], [], [], [], [], [], [], []
    shard = {}  # row -> frames, written at the end in one write (batched items)
    for m in members:
        # A sequence of a grouped item that fails (corrupt file, bad labels) does not take the
        # others down: its rows stay empty, the others are written and recorded, and the record
        # names it, so the item is not fresh and a rerun redoes the shard whole (decode.fresh).
        mark = [len(part) for part in (ids, rows, cameras, hands, poses, warnings)]
        try:
            if m["info"]["problem"]:
                raise SourceError(m["info"]["problem"])
            info = SequenceInfo(**m["info"])
            geo = pre.frame_geometry(info.width, info.height, payload["height"], payload["pad_multiple"])
            k = pre.preprocess_intrinsics(source.intrinsics(info), geo)
            first_frame = m["first_segment"] * num_frames
            planned = m["rows"]
            written = []
            # 1. Frames: one shard per segment, written as each segment completes (k = 1), or
            # buffered for the item's one shard write (k > 1).
            buffer, frames_read = [], 0
            for frame in source.read_frames(info, first_frame, first_frame + len(planned) * num_frames):
                frames_read += 1
                buffer.append(pre.preprocess_frame(frame, geo))
                if len(buffer) == num_frames:
                    row = planned[len(written)]
                    if batched:
                        shard[row] = np.stack(buffer)
                    else:
                        checksums.append(store.write_segment(payload["grid"], row, np.stack(buffer)))
                    written.append(first_frame + len(written) * num_frames)
                    buffer = []
            where = info.extra.get("path", info.sequence)
            if not written:
                raise SourceError(
                    f"{where}: decoded {frames_read} frame(s) from frame {first_frame}, fewer than one segment of "
                    f"{num_frames} (the file is shorter than its header says: truncated or corrupt?); re-encode it"
                )
            if len(written) < len(planned):
                warnings.append(
                    f"{where}: file ended after {first_frame + frames_read} frames, header said {info.num_frames}; "
                    f"kept {len(written)} of {len(planned)} planned segment(s)"
                )
            # 2. Table rows of the segments actually written, numbered in the dataset's own frames.
            starts = [info.frame_offset + frame for frame in written]
            member_ids = [seg.segment_id(info.dataset, info.sequence, start) for start in starts]
            cameras += [
                dict(
                    segment_id=sid,
                    dataset=info.dataset,
                    sequence=info.sequence,
                    start_frame=start,
                    num_frames=num_frames,
                    fps=info.fps,
                    width=geo.width,
                    height=geo.height,
                    fx=k.fx,
                    fy=k.fy,
                    cx=k.cx,
                    cy=k.cy,
                    split=info.split,
                )
                for sid, start in zip(member_ids, starts)
            ]
            hands.append(_hands_rows(source.read_hands(info), member_ids, written, num_frames))
            poses.append(_pose_rows(source.read_camera_poses(info), member_ids, written, num_frames))
            ids += member_ids
            rows += planned[: len(written)]
        except Exception as exc:  # noqa: BLE001 — one member's failure is reported, the others go on
            if not batched:
                raise
            for row in m["rows"]:
                shard.pop(row, None)
            for part, n in zip((ids, rows, cameras, hands, poses, warnings), mark):
                del part[n:]
            failed.append(f"{type(exc).__name__}: {exc}")
    if batched and len(failed) == len(members):
        raise SourceError("; ".join(failed))
    if batched:
        checksums = store.write_segments(payload["grid"], shard)

    index = pa.Table.from_pydict(
        {"segment_id": ids, "grid": [payload["grid"]] * len(ids), "row": rows}, schema=seg.INDEX_SCHEMA
    )
    hands_table = pa.concat_tables(hands) if len(hands) > 1 else hands[0]
    poses_table = pa.concat_tables(poses) if len(poses) > 1 else poses[0]
    table_sum = store.write_item_tables(
        _stem(payload["item_id"]), tables.cameras_table(cameras), hands_table, index, poses_table
    )

    # 3. The completion record, last. Its checksum covers exactly what `item_checksum`
    # recomputes from disk on resume.
    record = {"grid": payload["grid"], "rows": rows, "segments": ids}
    record["input_identity"] = payload.get("input_identity")
    if failed:
        record["failed"] = failed
    checksum = art.stable_hash(checksums + [table_sum])
    files = store.stamps(payload["grid"], rows, _stem(payload["item_id"]))  # resume checks these cheaply
    record_done(payload, payload["root"], payload["item_id"], checksum, record, files)
    if failed:
        raise SourceError(
            f"{len(failed)} of {len(members)} sequence(s) of this shard failed (the others are decoded and kept; "
            "a rerun redoes the shard): " + "; ".join(failed)
        )
    return {"segments": len(ids), "frames": len(ids) * num_frames, "warning": "; ".join(warnings) or None}


def _hands_rows(annotations, ids: list[str], starts: list[int], num_frames: int) -> pa.Table:
    """Annotations of the written segments as `hands` rows (frame index within the segment)."""
    by_start = dict(zip(starts, ids))
    rows = {
        k: [] for k in ("segment_id", "frame", "side", "joints3d", "vertices", "global_orient", "hand_pose", "betas")
    }
    for a in annotations:
        start = (a.frame // num_frames) * num_frames
        if start not in by_start:
            continue
        rows["segment_id"].append(by_start[start])
        rows["frame"].append(a.frame - start)
        for name in ("side", "joints3d", "vertices", "global_orient", "hand_pose", "betas"):
            rows[name].append(getattr(a, name))
    if not rows["segment_id"]:
        return tables.empty_hands_table()
    return tables.hands_table(**rows)


def _pose_rows(camera_to_world: np.ndarray | None, ids: list[str], starts: list[int], num_frames: int) -> pa.Table:
    """The source's camera poses (`Source.read_camera_poses`: [frames, 4, 4] camera-to-world, or None)
    of the written segments as `camera_poses` rows (frame within the segment); frames whose pose is
    not finite, or past the end of the source's array, have no row."""
    if camera_to_world is None:
        return tables.empty_camera_poses_table()
    pose = np.asarray(camera_to_world, dtype=np.float64)
    segment_ids, frames, chosen = [], [], []
    for sid, start in zip(ids, starts):
        local = np.arange(num_frames)
        keep = local[start + local < len(pose)]
        keep = keep[np.isfinite(pose[start + keep]).all(axis=(1, 2))]
        segment_ids += [sid] * len(keep)
        frames.append(keep)
        chosen.append(pose[start + keep])
    if not segment_ids:
        return tables.empty_camera_poses_table()
    return tables.camera_poses_table(segment_ids, np.concatenate(frames), np.concatenate(chosen))


register(DecodeStage())
