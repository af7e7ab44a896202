"""`decode`: dataset source → segment store (docs/architecture.md §2).

One work item per sequence, or per range of `decode.max_segments_per_item` segments for long
ones. A worker reads its frames from the source, resizes and pads them, writes each segment
into its own shard, writes its rows of the `cameras`, `hands` and index tables, and writes its
completion record last. Rows in the frame arrays are assigned here, at planning time.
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
from pipeline.context import RunContext
from pipeline.identity import hand_model_hash
from pipeline.runtime import resolve
from pipeline.stage import ItemizedStage, PipelineError, Plan, WorkItem, record_done, register
from stages.common import hand_model_folder
from vidihand.sources import preprocess as pre
from vidihand.sources.base import SequenceInfo, Source, SourceError

log = logging.getLogger("pipeline.decode")

# Keys of a source's kwargs that name where data lives: left out of provenance so that an
# artifact moved or copied elsewhere is still recognised (docs/architecture.md §2).
PATH_KEYS = {"root", "inputs", "path", "paths", "hand_model_path"}


def dataset_parts(dataset_cfg: dict) -> dict[str, dict]:
    """{name: dataset config}: the datasets of a composed config (`parts`, e.g. conf/dataset/mix.yaml),
    or the one dataset. Each keeps its own source, segment length and preprocessing (and so
    its own grid); segment ids start with each part's own dataset name, so they never collide."""
    parts = dataset_cfg.get("parts")
    if not parts:
        return {dataset_cfg.get("name", "dataset"): dataset_cfg}
    return {name: parts[name] for name in sorted(parts)}


def build_source(dataset_cfg: dict) -> Source:
    cls = resolve(dataset_cfg["source"])
    return cls(**dict(dataset_cfg.get("kwargs") or {}))


def _plain_kwargs(dataset_cfg: dict) -> dict:
    return {k: v for k, v in (dataset_cfg.get("kwargs") or {}).items() if k not in PATH_KEYS}


class DecodeStage(ItemizedStage):
    name = "decode"
    upstream = ()
    description = "decode videos/datasets into the segment store"
    work_fn = "stages.decode:decode_item"

    def plan(self, ctx: RunContext) -> Plan:
        per_item = int(self.settings(ctx).get("max_segments_per_item", 64))
        parts = dataset_parts(ctx.cfg["dataset"])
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
            "parts": {},
        }
        codec = frames_codec(self.settings(ctx), ctx.cfg["dataset"])
        if not codecs.is_lossless(codec):  # absent when lossless: stores made before codecs stay valid
            provenance["codec"] = codec
        for name, ds in parts.items():
            part_items, infos = self._plan_part(ctx, ds, root, grids, per_item)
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
        return Plan(root, layout.SEGMENTS, provenance, items, meta={"grids": grids, "codec": codec})

    def _plan_part(self, ctx: RunContext, ds: dict, root: Path, grids: dict[str, int], per_item: int):
        """Work items of one dataset (rows continue the shared per-grid counters)."""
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
        items: list[WorkItem] = []
        for info in infos:
            base = {
                "dataset": ds,
                "info": dataclasses.asdict(info),
                "input_identity": input_identity(info.extra.get("path")),
                "root": str(root),
                "num_cpus": self.settings(ctx).get("num_cpus", 1),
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
            if base["info"]["problem"]:
                items.append(
                    WorkItem(f"{info.dataset}/{info.sequence}:000000", dict(base, grid="", rows=[], first_segment=0))
                )
                continue
            geo = pre.frame_geometry(info.width, info.height, height, pad)
            grid = seg.grid_name(num_frames, geo.padded_height, geo.padded_width)
            for first in range(0, count, per_item):
                last = min(count, first + per_item)
                rows = list(range(grids.get(grid, 0), grids.get(grid, 0) + last - first))
                grids[grid] = grids.get(grid, 0) + len(rows)
                items.append(
                    WorkItem(
                        f"{info.dataset}/{info.sequence}:{first * num_frames:06d}",
                        dict(base, grid=grid, rows=rows, first_segment=first),
                    )
                )
        return items, infos

    def prepare(self, ctx: RunContext, plan: Plan) -> None:
        seg.SegmentStore(plan.root).create_arrays(plan.meta["grids"], plan.meta["codec"])

    def fresh(self, plan: Plan, item: WorkItem, record: dict) -> bool:
        """Whether the item's input is the one its record was made from (replaced footage is redone)."""
        return record.get("info", {}).get("input_identity") == item.payload.get("input_identity")

    def verify(self, plan: Plan, item: WorkItem, record: dict) -> bool:
        if not self.fresh(plan, item, record):
            log.warning("decode: %s: its input changed since it was decoded; redoing it", item.item_id)
            return False
        return item_checksum(seg.SegmentStore(plan.root), item.item_id, record["info"]) == record["checksum"]

    def finalize(self, ctx: RunContext, plan: Plan, complete: list[WorkItem]) -> None:
        seg.SegmentStore(plan.root).finalize([_stem(it.item_id) for it in complete])


def frames_codec(settings: dict, dataset_cfg: dict) -> dict:
    """`decode.codec`, else the dataset's `storage.frames` default (cache_schema/codecs.py)."""
    try:
        return codecs.resolve(settings.get("codec"), dataset_cfg, "frames", "decode.codec")
    except codecs.CodecError as exc:
        raise PipelineError(str(exc)) from None


SAMPLE_BYTES = 1 << 20  # hashed from the start, the middle and the end of each input file


def input_identity(path: str | None) -> str | None:
    """What tells replaced footage of the same size and length apart: the size and mtime of the
    input file (of every file of a folder of frames) and a hash of a bounded sample (start, middle
    and end; of the first and last file of a folder). None without a path."""
    if not path:
        return None
    root = Path(path)
    try:
        files = sorted(p for p in root.iterdir() if p.is_file()) if root.is_dir() else [root]
        h = hashlib.sha256()
        for file in files:
            stat = file.stat()
            h.update(f"{file.name}\0{stat.st_size}\0{stat.st_mtime_ns}\0".encode())
            if file is files[0] or file is files[-1] or len(files) == 1:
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
        parts.append(seg.table_checksum(*store.read_item_tables(_stem(item_id))))
    except Exception:  # missing or damaged data: the record does not hold
        return ""
    return art.stable_hash(parts)


# --------------------------------------------------------------------------- worker side


def decode_item(payload: dict) -> dict:
    info = SequenceInfo(**payload["info"])
    if info.problem:
        raise SourceError(info.problem)
    source = build_source(payload["dataset"])
    store = seg.SegmentStore(payload["root"])
    num_frames = payload["num_frames"]
    rows = payload["rows"]
    first_frame = payload["first_segment"] * num_frames
    geo = pre.frame_geometry(info.width, info.height, payload["height"], payload["pad_multiple"])
    k = pre.preprocess_intrinsics(source.intrinsics(info), geo)
    where = info.extra.get("path", info.sequence)

    # One OpenCV thread per Ray CPU: parallelism comes from running items side by side.
    cv2.setNumThreads(max(1, int(payload.get("num_cpus", 1))))

    # 1. Frames → one shard per segment.
    written, checksums, buffer, frames_read = [], [], [], 0
    for frame in source.read_frames(info, first_frame, first_frame + len(rows) * num_frames):
        frames_read += 1
        buffer.append(pre.preprocess_frame(frame, geo))
        if len(buffer) == num_frames:
            checksums.append(store.write_segment(payload["grid"], rows[len(written)], np.stack(buffer)))
            written.append(first_frame + len(written) * num_frames)
            buffer = []
    if not written:
        raise SourceError(
            f"{where}: decoded {frames_read} frame(s) from frame {first_frame}, fewer than one segment of "
            f"{num_frames} (the file is shorter than its header says: truncated or corrupt?); re-encode it"
        )
    warning = None
    if len(written) < len(rows):
        warning = (
            f"{where}: file ended after {first_frame + frames_read} frames, header said {info.num_frames}; "
            f"kept {len(written)} of {len(rows)} planned segment(s)"
        )

    # 2. Table rows of the segments actually written, numbered in the dataset's own frames.
    starts = [info.frame_offset + frame for frame in written]
    ids = [seg.segment_id(info.dataset, info.sequence, start) for start in starts]
    cameras = tables.cameras_table(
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
        for sid, start in zip(ids, starts)
    )
    hands = _hands_rows(source.read_hands(info), ids, written, num_frames)
    index = pa.Table.from_pydict(
        {"segment_id": ids, "grid": [payload["grid"]] * len(ids), "row": rows[: len(ids)]}, schema=seg.INDEX_SCHEMA
    )
    table_sum = store.write_item_tables(_stem(payload["item_id"]), cameras, hands, index)

    # 3. The completion record, last. Its checksum covers exactly what `item_checksum`
    # recomputes from disk on resume.
    record = {"grid": payload["grid"], "rows": rows[: len(ids)], "segments": ids}
    record["input_identity"] = payload.get("input_identity")
    checksum = art.stable_hash(checksums + [table_sum])
    record_done(payload, payload["root"], payload["item_id"], checksum, record)
    return {"segments": len(ids), "frames": len(ids) * num_frames, "warning": warning}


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


register(DecodeStage())
