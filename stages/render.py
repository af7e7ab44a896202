"""`render`: segment store → overlay targets `targets/{skeleton,mesh}` (docs/architecture.md §2).

Per segment: the input frames with every annotated hand alpha-blended on top — drawn also
where the scene occludes it — once as a skeleton and once as a shaded MANO mesh. Segments
whose labels are joints only (EgoDex-style) get a skeleton target only; their completion
record says so. Rows and grids are those of the segment store, so one index serves all.
"""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc

from cache_schema import artifact as art
from cache_schema import codecs, layout, tables
from cache_schema import segments as seg
from cache_schema.layout import TARGET_KINDS
from pipeline.context import RunContext
from pipeline.identity import hand_model_hash
from pipeline.stage import ItemizedStage, PipelineError, Plan, StageStatus, WorkItem, record_done, register
from stages.common import finetune_enabled, hand_model_folder, segment_overlays


def kind_store(targets_root: str | Path, kind: str) -> seg.SegmentStore:
    """The overlay frames of one kind, laid out like the segment store's frames."""
    return seg.SegmentStore(layout.target_kind(targets_root, kind))


class RenderStage(ItemizedStage):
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
        return super().run(ctx, runtime)

    def plan(self, ctx: RunContext) -> Plan:
        s = self.settings(ctx)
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
            "alpha": float(s.get("alpha", 0.6)),
            "kinds": list(s.get("kinds", TARGET_KINDS)),
            "hand_model_sha256": hand_model_hash(folder),
        }
        codec = targets_codec(s, ctx.cfg["dataset"])
        if not codecs.is_lossless(codec):  # absent when lossless: targets made before codecs stay valid
            provenance["codec"] = codec
        return Plan(
            ctx.layout.targets,
            layout.TARGETS,
            provenance,
            items,
            meta={"grids": meta.extra.get("grids", {}) if meta else {}, "codec": codec},
            data={"hand_model": str(folder), "segments_root": str(seg_root)},
        )

    def prepare(self, ctx: RunContext, plan: Plan) -> None:
        for kind in self.settings(ctx).get("kinds", TARGET_KINDS):
            kind_store(plan.root, kind).create_arrays(plan.meta["grids"], plan.meta["codec"])

    def payloads(self, ctx: RunContext, plan: Plan, todo: list[WorkItem]) -> list[dict]:
        s = self.settings(ctx)
        common = {
            "root": str(plan.root),
            "segments_root": plan.data["segments_root"],
            "hand_model": plan.data["hand_model"],
            "alpha": float(s.get("alpha", 0.6)),
            "kinds": list(s.get("kinds", TARGET_KINDS)),
        }
        return [dict(it.payload, item_id=it.item_id, **common) for it in todo]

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
        seg_root = Path(plan.data["segments_root"])
        for kind in self.settings(ctx).get("kinds", TARGET_KINDS):
            folder = layout.target_kind(plan.root, kind)
            folder.mkdir(parents=True, exist_ok=True)
            # The kind's index lists the segments that have a target of that kind.
            have = {
                it.item_id
                for it in complete
                if kind in (art.read_done(plan.root, it.item_id) or {}).get("info", {}).get("kinds", [])
            }
            index = seg.SegmentStore(seg_root).index_table()
            index = index.filter(pc.is_in(index.column("segment_id"), value_set=pa.array(sorted(have), pa.string())))
            tables.write_table(index, folder / seg.INDEX)


def targets_codec(settings: dict, dataset_cfg: dict) -> dict:
    """`render.codec`, else the dataset's `storage.targets` default (cache_schema/codecs.py)."""
    try:
        return codecs.resolve(settings.get("codec"), dataset_cfg, "targets", "render.codec")
    except codecs.CodecError as exc:
        raise PipelineError(str(exc)) from None


# --------------------------------------------------------------------------- worker side


def render_item(payload: dict) -> dict:
    store = seg.SegmentStore(payload["segments_root"])
    sid = payload["segment_id"]
    out = segment_overlays(
        store, sid, payload["grid"], payload["row"], payload["kinds"], payload["hand_model"], payload["alpha"]
    )
    sums = [
        kind_store(payload["root"], kind).write_segment(payload["grid"], payload["row"], frames)
        for kind, frames in out.items()
    ]
    files = [
        stamp
        for kind in out
        for stamp in kind_store(payload["root"], kind).stamps(
            payload["grid"], [payload["row"]], artifact_root=Path(payload["root"])
        )
    ]  # resume and status check these with a stat each
    record_done(payload, payload["root"], payload["item_id"], art.stable_hash(sums), {"kinds": list(out)}, files)
    return {"kinds": list(out)}


register(RenderStage())
