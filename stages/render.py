"""`render`: segment store → overlay targets `targets/{skeleton,mesh}` (docs/architecture.md §2).

Per segment: the input frames with every annotated hand alpha-blended on top — drawn also
where the scene occludes it — once as a skeleton and once as a shaded MANO mesh. Segments
whose labels are joints only (EgoDex-style) get a skeleton target only; their completion
record says so. Rows and grids are those of the segment store, so one index serves all.

Shards follow the segment store's (`extra.shard_segments` = k, decode's `decode.shard_segments`):
a target shard file holds the k rows of one segment-store shard. Work items stay one per segment
(status and plan count segments); the driver sends one payload per target shard (its planned
segments), the worker writes one shard file per kind and ONE completion record for them.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from cache_schema import artifact as art
from cache_schema import codecs, layout, records, tables
from cache_schema import segments as seg
from cache_schema.layout import TARGET_KINDS
from cache_schema.storage import location, zarr_location
from cache_schema.targets import drawn_kinds
from pipeline.context import RunContext
from pipeline.identity import hand_model_hash
from pipeline.stage import ItemizedStage, PipelineError, Plan, StageStatus, WorkItem, record_done_many, register
from stages.common import (
    finetune_enabled,
    group_values,
    hand_model_folder,
    hand_model_here,
    hand_model_source,
    segment_overlays,
)

log = logging.getLogger("pipeline.render")

REBUILD = "python -m pipeline run stage=render force=true"


def kind_store(targets_root: str | Path, kind: str) -> seg.SegmentStore:
    """The overlay frames of one kind, laid out like the segment store's frames."""
    return seg.SegmentStore(layout.target_kind(targets_root, kind))


def segments_shard(meta) -> int:
    """k: segments per shard file of the segment store (1 for stores made before shards were batched)."""
    return int((meta.extra if meta else {}).get("shard_segments", 1) or 1)


@dataclass(frozen=True)
class RenderSettings:
    """conf/stages/render.yaml's keys the stage reads, once per call (a missing key is named, never
    filled in with a second copy of the default). `num_cpus`/`num_gpus` are the actors'
    (pipeline/actor_setup.py)."""

    kinds: list[str]  # the overlay targets to draw (TARGET_KINDS or a subset)
    alpha: float  # overlay opacity
    codec: object  # None: the dataset's storage.targets default (cache_schema/codecs.py)

    @classmethod
    def from_config(cls, cfg: dict) -> RenderSettings:
        v = group_values(cls, cfg, "render")
        return cls(kinds=list(v["kinds"]), alpha=float(v["alpha"]), codec=v["codec"])


class RenderStage(ItemizedStage):
    object_store = True  # its data files go through cache_schema/storage/ (docs/object_storage.md)
    name = "render"
    upstream = ("decode",)
    description = "draw skeleton and mesh hand overlays onto every labelled segment"
    work_fn = "stages.render:render_item"

    def needed_by_all(self, ctx: RunContext) -> bool:
        """Whether `stage=all` must materialise the targets: only when `encode` reads them from the
        store (`encode.targets=store` with fine-tuning on); otherwise `encode` draws them in memory
        and `stage=render` materialises them on request (previews, another consumer)."""
        encode = dict(ctx.cfg.get("encode") or {})
        return str(encode.get("targets", "render")) == "store" and finetune_enabled(ctx.cfg)

    def _why(self, ctx: RunContext) -> str:
        if not finetune_enabled(ctx.cfg):
            return "finetune.enabled=false: nothing reads the targets"
        return "encode.targets=render: encode draws the targets in memory"

    def status(self, ctx: RunContext) -> StageStatus:
        state = super().status(ctx)
        if state.state == "missing" and not self.needed_by_all(ctx):
            return StageStatus("complete", detail=f"not needed ({self._why(ctx)}); stage=render materialises them")
        return state

    def run(self, ctx: RunContext, runtime) -> int:
        if str(ctx.cfg.get("stage", "all")) == "all" and not self.needed_by_all(ctx):
            print(
                "render: skipped (encode draws the targets in memory: encode.targets=render); stage=render writes them"
            )
            return 0
        if not ctx.force:  # before the generic provenance refusal: say what differs and the command
            self._refuse_other_layout(self.planned(ctx))
        return super().run(ctx, runtime)

    def plan(self, ctx: RunContext) -> Plan:
        s = RenderSettings.from_config(ctx.cfg)
        seg_root = ctx.layout.segments
        meta = art.read_meta(seg_root)
        items = []
        if meta is not None and (seg_root / seg.INDEX).exists():
            for sid, (grid, row) in sorted(seg.SegmentStore(seg_root).index().items()):
                items.append(WorkItem(sid, {"segment_id": sid, "grid": grid, "row": row}))
        folder = hand_model_folder(ctx.cfg)
        provenance = {
            "schema": layout.TARGETS.name,
            "version": layout.TARGETS.version,
            "segments": meta.provenance if meta else None,
            "alpha": s.alpha,
            "kinds": s.kinds,
            "hand_model_sha256": hand_model_hash(folder),
        }
        codec = targets_codec(s.codec, ctx.cfg["dataset"])
        if not codecs.is_lossless(codec):  # absent when lossless: targets made before codecs stay valid
            provenance["codec"] = codec
        shard = segments_shard(meta)
        # The shard layout, as decode records its own: absent for k = 1, so targets made before
        # shards were batched stay valid over a k = 1 segment store; over a k > 1 store such
        # (one-shard-per-segment) targets are another provenance, refused with REBUILD.
        if shard > 1:
            provenance["shard_segments"] = shard
        return Plan(
            ctx.layout.targets,
            layout.TARGETS,
            provenance,
            items,
            meta={"grids": meta.extra.get("grids", {}) if meta else {}, "codec": codec, "shard_segments": shard},
            # on an object store the URL, which each worker stages on its own node (hand_model_here)
            data={"hand_model": hand_model_source(ctx.cfg), "segments_root": str(seg_root)},
        )

    def _refuse_other_layout(self, plan: Plan) -> None:
        """A targets store whose shards hold another number of segments than the segment store's
        (e.g. one shard per segment, made before render batched its shards, over a k = 8 store) is
        refused with the command that rebuilds it: its rows cannot be rewritten shard by shard."""
        import zarr

        if art.read_meta(plan.root) is None:
            return
        want = plan.meta["shard_segments"]
        for kind in TARGET_KINDS:
            group_path = layout.target_kind(plan.root, kind) / seg.FRAMES
            if not group_path.exists():
                continue
            group = zarr.open_group(zarr_location(group_path), mode="r")
            for name in group.array_keys():
                have = seg.shard_rows(group[name])
                if have != want:
                    raise PipelineError(
                        f"{group_path / name}: holds {have} segment(s) per shard file, the segment store "
                        f"{plan.data['segments_root']} holds {want} (its decode.shard_segments); targets/ follows "
                        f"the segment store's layout. Rebuild it: {REBUILD} (same overrides)"
                    )

    def prepare(self, ctx: RunContext, plan: Plan) -> None:
        for kind in RenderSettings.from_config(ctx.cfg).kinds:
            try:
                kind_store(plan.root, kind).create_arrays(
                    plan.meta["grids"], plan.meta["codec"], plan.meta["shard_segments"]
                )
            except art.ArtifactError as exc:
                raise PipelineError(f"{exc} (for targets: {REBUILD})") from None

    def _todo(self, plan: Plan) -> list[WorkItem]:
        """The items to run, plus the complete items sharing a target shard with one of them: a
        shard is written whole (cache_schema/segments.py), so the payload re-renders every planned
        row of it (deterministic: the same bytes) rather than reading the complete rows back from
        a shard that may be the damaged one. Their records are dropped first, so each item is
        vouched for by one record file only (≈ N / k files) and a kill loses only the shard."""
        todo = super()._todo(plan)
        k = plan.meta["shard_segments"]
        if k == 1 or not todo:
            return todo
        shards = {(it.payload["grid"], it.payload["row"] // k) for it in todo}
        queued = {it.item_id for it in todo}
        mates = [
            it
            for it in plan.items
            if it.item_id not in queued and (it.payload["grid"], it.payload["row"] // k) in shards
        ]
        if mates:
            log.info("render: re-rendering %d complete segment(s) sharing a shard with the items to run", len(mates))
            art.remove_done_many(plan.root, [it.item_id for it in mates])
        return todo + mates

    def payloads(self, ctx: RunContext, plan: Plan, todo: list[WorkItem]) -> list[dict]:
        """One payload per target shard: the todo segments of rows [s*k, (s+1)*k) of one grid."""
        s = RenderSettings.from_config(ctx.cfg)
        k = plan.meta["shard_segments"]
        common = {
            "root": str(plan.root),
            "segments_root": plan.data["segments_root"],
            "hand_model": plan.data["hand_model"],
            "alpha": s.alpha,
            "kinds": s.kinds,
        }
        groups: dict[tuple[str, int], list[WorkItem]] = defaultdict(list)
        for it in todo:
            groups[(it.payload["grid"], it.payload["row"] // k)].append(it)
        out = []
        for (grid, _), members in sorted(groups.items()):
            members.sort(key=lambda it: it.payload["row"])
            name = members[0].item_id + (f"+{len(members) - 1}" if len(members) > 1 else "")
            segments = [{"segment_id": it.item_id, "row": it.payload["row"]} for it in members]
            out.append(dict(common, item_id=name, grid=grid, segments=segments))
        return out

    def verify(self, plan: Plan, item: WorkItem, record: dict) -> bool:
        sums = []
        for kind in record["info"]["kinds"]:
            try:
                frames = kind_store(plan.root, kind).read_segment(item.payload["grid"], item.payload["row"])
            except Exception:
                return False
            sums.append(seg.frames_checksum(frames))
        return art.stable_hash(sums) == record["checksum"]

    def finalize(self, ctx: RunContext, plan: Plan, complete: list[WorkItem]) -> None:
        seg_root = location(plan.data["segments_root"])
        drawn = drawn_kinds(art.completion_index(plan.root), [it.item_id for it in complete])
        index = seg.SegmentStore(seg_root).index_table()
        for kind in RenderSettings.from_config(ctx.cfg).kinds:
            folder = layout.target_kind(plan.root, kind)
            folder.mkdir(parents=True, exist_ok=True)
            # The kind's index lists the segments that have a target of that kind.
            have = drawn.get(kind, pa.array([], pa.string()))
            tables.write_table(index.filter(pc.is_in(index.column("segment_id"), value_set=have)), folder / seg.INDEX)


def targets_codec(codec, dataset_cfg: dict) -> dict:
    """`render.codec`, else the dataset's `storage.targets` default (cache_schema/codecs.py)."""
    try:
        return codecs.resolve(codec, dataset_cfg, "targets", "render.codec")
    except codecs.CodecError as exc:
        raise PipelineError(str(exc)) from None


# --------------------------------------------------------------------------- worker side


def render_item(payload: dict) -> dict:
    """One target shard: its segments rendered one by one, kind by kind, each kind's shard file
    written in ONE zarr write, then ONE completion record for every segment that rendered.

    Memory: kind-major, so at most the k segments of ONE kind are buffered (k * T*H*W*3 bytes:
    627 MB for k = 8 at 81x480x672), never both kinds' (another 627 MB). `write_segments` then
    adds ~3x that while it encodes the shard (its block copy, zarr's encoded shard): measured peak
    RSS ~2.6 GB for one k = 8 payload at 81x480x672, the same as a k = 8 decode item's write.
    The price is one more read of a segment's input frames (and camera, hands) per extra kind:
    ~0.3 s per segment against ~5.6 s per segment for the whole payload (both measured on one
    core of this machine; see the render-batch report in issue #12).

    A segment that fails (bad labels, a missing camera row) fails alone: its rows stay empty, the
    others are recorded, the error names it; a rerun re-renders its shard whole (`_todo`)."""
    store = seg.SegmentStore(payload["segments_root"])
    root, grid, segments = location(payload["root"]), payload["grid"], payload["segments"]
    drawn: dict[str, list[str]] = {s["segment_id"]: [] for s in segments}
    sums: dict[str, list[str]] = {s["segment_id"]: [] for s in segments}
    errors: dict[str, str] = {}
    stamps: dict[str, list] = {}  # kind -> stamps of its shard file (every segment here shares it)
    for kind in payload["kinds"]:
        shard: dict[int, np.ndarray] = {}  # row -> this kind's frames, for the one write of its shard
        owner: dict[int, str] = {}
        for s in segments:
            sid = s["segment_id"]
            if sid in errors:
                continue
            try:
                out = segment_overlays(
                    store, sid, grid, s["row"], [kind], hand_model_here(payload["hand_model"]), payload["alpha"]
                )
            except Exception as exc:  # noqa: BLE001 — one segment's failure is reported, the others go on
                if len(segments) == 1:
                    raise
                errors[sid] = f"{sid}: {type(exc).__name__}: {exc}"
                continue
            if kind in out:  # a mesh needs every hand's vertices: joints-only labels get a skeleton only
                shard[s["row"]], owner[s["row"]] = out[kind], sid
        if not shard:
            continue
        for row, checksum in zip(sorted(shard), kind_store(root, kind).write_segments(grid, shard)):
            sums[owner[row]].append(checksum)
            drawn[owner[row]].append(kind)
        del shard
        # resume and status check these with a stat each
        stamps[kind] = kind_store(root, kind).stamps(grid, [segments[0]["row"]], artifact_root=root)
    entries = [
        records.entry(
            s["segment_id"],
            art.stable_hash(sums[s["segment_id"]]),  # as `verify` recomputes: one checksum per drawn kind
            {"kinds": drawn[s["segment_id"]]},
            [f for kind in drawn[s["segment_id"]] for f in stamps[kind]],
        )
        for s in segments
        if s["segment_id"] not in errors
    ]
    if errors and not entries:
        raise RuntimeError(f"every segment of this shard failed: {'; '.join(errors.values())}")
    record_done_many(payload, root, entries)
    if errors:
        raise RuntimeError(
            f"{len(errors)} of {len(segments)} segment(s) of this shard failed (the others are rendered and "
            f"recorded; a rerun re-renders the shard): " + "; ".join(errors.values())
        )
    return {"segments": len(entries), "kinds": sorted({k for e in entries for k in e["info"]["kinds"]})}


register(RenderStage())
