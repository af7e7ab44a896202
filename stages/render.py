"""`render`: segment store → overlay targets `targets/{skeleton,mesh}` (docs/architecture.md §2).

Per segment: the input frames with every annotated hand alpha-blended on top — drawn also
where the scene occludes it — once as a skeleton and once as a shaded MANO mesh. Segments
whose labels are joints only (EgoDex-style) get a skeleton target only; their completion
record says so. Rows and grids are those of the segment store, so one index serves all.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from cache_schema import artifact as art
from cache_schema import layout, tables
from cache_schema import segments as seg
from cache_schema.layout import TARGET_KINDS
from pipeline.context import RunContext
from pipeline.identity import hand_model_hash
from pipeline.stage import ItemizedStage, Plan, WorkItem, record_done, register
from stages.common import hand_model_folder
from vidihand.hands.render import draw_mesh_overlay, draw_skeleton_overlay


def kind_store(targets_root: str | Path, kind: str) -> seg.SegmentStore:
    """The overlay frames of one kind, laid out like the segment store's frames."""
    return seg.SegmentStore(layout.target_kind(targets_root, kind))


class RenderStage(ItemizedStage):
    name = "render"
    upstream = ("decode",)
    description = "draw skeleton and mesh hand overlays onto every labelled segment"
    work_fn = "stages.render:render_item"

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
        return Plan(
            ctx.layout.targets,
            layout.TARGETS,
            provenance,
            items,
            meta={"grids": meta.extra.get("grids", {}) if meta else {}},
            data={"hand_model": str(folder), "segments_root": str(seg_root)},
        )

    def prepare(self, ctx: RunContext, plan: Plan) -> None:
        for kind in self.settings(ctx).get("kinds", TARGET_KINDS):
            kind_store(plan.root, kind).create_arrays(plan.meta["grids"])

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


# --------------------------------------------------------------------------- worker side

_MODELS: dict[str, dict] = {}


def _faces(folder: str) -> dict[str, np.ndarray]:
    if folder not in _MODELS:
        from vidihand.hands.mano import load_hand_models

        _MODELS[folder] = {side: m.faces for side, m in load_hand_models(folder).items()}
    return _MODELS[folder]


def render_item(payload: dict) -> dict:
    store = seg.SegmentStore(payload["segments_root"])
    sid = payload["segment_id"]
    frames = store.read_segment(payload["grid"], payload["row"])
    camera = _camera(store, sid)
    hands = store.hands_for(sid)
    joints = tables.hand_array(hands, "joints3d")
    vertices = tables.hand_array(hands, "vertices")
    has_mesh = np.asarray(hands.column("vertices").is_valid()) if hands.num_rows else np.zeros(0, bool)
    sides = hands.column("side").to_pylist()
    frame_of = np.asarray(hands.column("frame").to_numpy(zero_copy_only=False)) if hands.num_rows else np.zeros(0, int)
    K = (camera["fx"], camera["fy"], camera["cx"], camera["cy"])
    w, h = camera["width"], camera["height"]
    # Meshes need every labelled hand of the segment to have vertices: a target with some hands
    # missing would teach the model to drop them.
    kinds = [k for k in payload["kinds"] if k == "skeleton" or (k == "mesh" and has_mesh.all())]
    out = {kind: frames.copy() for kind in kinds}
    faces = _faces(payload["hand_model"]) if "mesh" in kinds else None
    for t in range(frames.shape[0]):
        rows = np.flatnonzero(frame_of == t)
        if not len(rows):
            continue
        view = frames[t, :h, :w]  # draw on the unpadded image; padding stays black
        if "skeleton" in out:
            out["skeleton"][t, :h, :w] = draw_skeleton_overlay(
                view, [(sides[i], joints[i]) for i in rows], K, alpha=payload["alpha"]
            )
        if "mesh" in out:
            out["mesh"][t, :h, :w] = draw_mesh_overlay(
                view, [(sides[i], vertices[i]) for i in rows], faces, K, alpha=payload["alpha"]
            )
    sums = [
        kind_store(payload["root"], kind).write_segment(payload["grid"], payload["row"], out[kind]) for kind in kinds
    ]
    record_done(payload, payload["root"], payload["item_id"], art.stable_hash(sums), {"kinds": kinds})
    return {"kinds": kinds}


def _camera(store: seg.SegmentStore, sid: str) -> dict:
    cams = store.cameras()
    row = cams.filter(pc.equal(cams.column("segment_id"), sid)).to_pylist()
    return row[0]


register(RenderStage())
