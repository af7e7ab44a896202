"""`extract`: segment store → feature cache (docs/architecture.md §2) on a pool of backbone actors.

Work items are (segment, tap) pairs, so adding a tap to an existing cache computes only the
new pairs. The missing taps of one segment are captured together in one sampling pass (the
pass stops at the last tap's step, and its last transformer call at the deepest layer still
needed). Each actor loads the backbone once; activations are written by the actor straight
into the segment's shard, and only a small manifest returns to the driver.
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc

from cache_schema import artifact as art
from cache_schema import features as feat
from cache_schema import layout, records
from cache_schema import segments as seg
from pipeline.context import RunContext
from pipeline.identity import backbone_identity
from pipeline.stage import ItemizedStage, PipelineError, Plan, WorkItem, record_done_many, register
from stages.common import ensure_prompt_embedding, final_vace_checkpoint, finetune_enabled
from vidihand.conventions import WAN_NUM_LAYERS, token_grid

log = logging.getLogger("pipeline.extract")

# Segments per payload (one actor call, one completion record). A kill loses at most this many
# segments per actor (on a GPU about a minute each at 81x480x672), while the record files of a
# run shrink k-fold (1 M segments: 125 k records instead of 1 M per tap). 8 keeps the loss to
# minutes per actor and the records far below the shard files in number.
SEGMENTS_PER_ITEM = 8


def feature_grid(segment_grid: str) -> str:
    """Segment grid `T×H_pad×W_pad` → feature grid `F_lat×H_pat×W_pat` (docs/conventions.md)."""
    t, h, w = seg.parse_grid(segment_grid)
    return feat.grid_name(*token_grid(t, h, w))


def sampler_settings(cfg: dict) -> dict:
    """The sampling schedule: the backbone group's, with any non-null `extract.sampler` value on top."""
    chosen = dict(cfg["backbone"].get("sampler") or {})
    chosen.update({k: v for k, v in ((cfg.get("extract") or {}).get("sampler") or {}).items() if v is not None})
    return chosen


def tap_names(cfg: dict) -> list:
    return list((cfg.get("extract") or {}).get("taps") or cfg["backbone"].get("default_taps") or [])


def explicit_vace_checkpoint(cfg: dict) -> str | None:
    return (cfg.get("extract") or {}).get("vace_checkpoint") or cfg["backbone"].get("vace_checkpoint") or None


def finetune_applies(cfg: dict) -> bool:
    """Whether this run extracts with the finetune stage's result (enabled, no explicit checkpoint)."""
    return finetune_enabled(cfg) and explicit_vace_checkpoint(cfg) is None


def backbone_config(cfg: dict) -> dict:
    """The backbone group as `vidihand.backbone.build_backbone` takes it, with the fine-tuned
    VACE checkpoint (if any) that this run must apply: an explicit one, else — when fine-tuning
    is enabled — the finished fine-tune curriculum's (its last phase's published VACE file)."""
    bb = {k: v for k, v in cfg["backbone"].items() if k not in ("sampler", "default_taps")}
    ckpt = explicit_vace_checkpoint(cfg)
    if ckpt is None and finetune_applies(cfg):
        final = final_vace_checkpoint(cfg)
        ckpt = str(final) if final is not None else None
    bb["vace_checkpoint"] = ckpt
    return bb


class ExtractStage(ItemizedStage):
    name = "extract"
    upstream = ("decode", "finetune")  # every possible input (for the DAG order); upstream_for: this config's
    description = "backbone activations at the configured taps → feature cache"
    work_fn = "stages.extract:extract_item"
    actor_setup = "stages.extract:setup_actor"

    def upstream_for(self, ctx: RunContext) -> tuple[str, ...]:
        return ("decode", "finetune") if finetune_applies(ctx.cfg) else ("decode",)

    def _identity(self, ctx: RunContext) -> dict:
        """The backbone's identity (hashes its weights: once per run)."""
        bb = backbone_config(ctx.cfg)
        return ctx.once(("backbone_identity", art.stable_hash(bb)), lambda: backbone_identity(bb))

    def plan(self, ctx: RunContext) -> Plan:
        from vidihand.backbone import SamplerSettings, extraction_provenance, parse_taps, schedule_provenance

        cfg = ctx.cfg
        s = self.settings(ctx)
        seg_root = ctx.layout.segments
        seg_meta = art.read_meta(seg_root)
        if seg_meta is None or not (seg_root / seg.INDEX).exists():
            items, grids, index = [], {}, pa.Table.from_pylist([], schema=feat.INDEX_SCHEMA)
        else:
            store = seg.SegmentStore(seg_root)
            # Arrow columns, not rows: at a million segments a dict per row costs gigabytes.
            cameras = store.cameras()
            seg_index = store.index_table().sort_by("segment_id")
            at = pc.index_in(seg_index.column("segment_id"), value_set=cameras.column("segment_id"))
            if at.null_count:
                raise PipelineError(
                    f"{seg_root}: its index names segments its cameras table lacks; rebuild it: "
                    "python -m pipeline run stage=decode force=true"
                )
            split = cameras.column("split").take(at)
            keep = pc.is_in(split, value_set=pa.array(list(s["splits"]), pa.string())) if s.get("splits") else None
            if s.get("datasets"):  # e.g. [arctic, hot3d]: a train-only EgoDex is never extracted
                of_dataset = pc.is_in(
                    cameras.column("dataset").take(at), value_set=pa.array(list(s["datasets"]), pa.string())
                )
                keep = of_dataset if keep is None else pc.and_(keep, of_dataset)
            num_steps = SamplerSettings.from_dict(sampler_settings(cfg)).num_steps
            taps = [t.name for t in parse_taps(tap_names(cfg), WAN_NUM_LAYERS, num_steps)]
            seg_grids = seg_meta.extra.get("grids", {})
            grids = {feature_grid(g): seg_grids[g] for g in seg_grids}
            columns = {
                "segment_id": seg_index.column("segment_id"),
                "segment_grid": seg_index.column("grid"),
                "row": seg_index.column("row"),
                "split": split,
                "num_frames": cameras.column("num_frames").take(at),
            }
            if keep is not None:
                columns = {k: pc.filter(v, keep) for k, v in columns.items()}
            known = sorted(set(pc.unique(columns["segment_grid"]).to_pylist()))
            fgrids = pa.array([feature_grid(g) for g in known], pa.string())
            columns["grid"] = fgrids.take(pc.index_in(columns["segment_grid"], value_set=pa.array(known, pa.string())))
            items = []
            for sid, grid, fgrid, row in zip(
                *(columns[c].to_pylist() for c in ("segment_id", "segment_grid", "grid", "row"))
            ):
                for tap in taps:
                    items.append(
                        WorkItem(
                            feat.item_id(sid, tap),
                            {"segment_id": sid, "tap": tap, "segment_grid": grid, "grid": fgrid, "row": row},
                        )
                    )
            columns.pop("segment_grid")
            index = pa.table(columns).select(feat.INDEX_SCHEMA.names).cast(feat.INDEX_SCHEMA)
        provenance = {
            "schema": layout.FEATURES.name,
            "version": layout.FEATURES.version,
            "backbone": self._identity(ctx),
            "sampler": {
                **SamplerSettings.from_dict(sampler_settings(cfg)).to_dict(),
                "schedule": schedule_provenance(SamplerSettings.from_dict(sampler_settings(cfg))),
            },
            "dtype": s.get("dtype", "float16"),
            "segments": seg_meta.provenance if seg_meta else None,
            **extraction_provenance(backbone_config(cfg)),  # the backbone-comparison rows only
        }
        return Plan(
            ctx.layout.features,
            layout.FEATURES,
            provenance,
            items,
            meta={"grids": grids, "taps": sorted({i.payload["tap"] for i in items})},
            data={"index": index},
        )

    def prepare(self, ctx: RunContext, plan: Plan) -> None:
        s = self.settings(ctx)
        cache = feat.FeatureCache(plan.root)
        had_taps = (plan.root / feat.FEATURES).exists() and cache.taps()
        ident = self._identity(ctx)
        config = ident.get("transformer_config") or ident["configs"]["transformer"]
        channels = int(config["num_attention_heads"]) * int(config["attention_head_dim"])
        new = cache.create_arrays(
            plan.meta["grids"], plan.meta["taps"], channels, s.get("dtype", "float16"), s.get("codec", "none")
        )
        if had_taps and new:
            log.info(
                "extract: adding tap(s) %s to an existing cache with %s; only the missing (segment, tap) "
                "pairs are computed",
                new,
                had_taps,
            )
        cache.write_index(plan.data["index"])
        ensure_prompt_embedding(ctx.cfg["backbone"], plan.root / feat.PROMPT)

    def payloads(self, ctx: RunContext, plan: Plan, todo: list[WorkItem]) -> list[dict]:
        """The missing taps of a segment share one sampling pass; `extract.segments_per_item`
        segments of one grid (consecutive rows) share one payload, one actor call and ONE
        completion record, so a run of N segments writes about N / k record files."""
        per_item = int(self.settings(ctx).get("segments_per_item", SEGMENTS_PER_ITEM))
        if per_item < 1:
            raise PipelineError(f"extract.segments_per_item={per_item} must be at least 1")
        by_segment: dict[str, list[WorkItem]] = defaultdict(list)
        for item in todo:
            by_segment[item.payload["segment_id"]].append(item)
        by_grid: dict[str, list[dict]] = defaultdict(list)
        for sid, items in by_segment.items():
            first = items[0].payload
            by_grid[first["grid"]].append(
                {
                    "segment_id": sid,
                    "segment_grid": first["segment_grid"],
                    "row": first["row"],
                    "item_ids": [i.item_id for i in items],
                    "taps": [i.payload["tap"] for i in items],
                }
            )
        out = []
        for grid, segments in sorted(by_grid.items()):
            segments.sort(key=lambda x: x["row"])
            for start in range(0, len(segments), per_item):
                group = segments[start : start + per_item]
                name = group[0]["segment_id"] + (f"+{len(group) - 1}" if len(group) > 1 else "")
                out.append(
                    {
                        "item_id": name,
                        "grid": grid,
                        "segments": group,
                        "root": str(plan.root),
                        "segments_root": str(ctx.layout.segments),
                    }
                )
        return out

    def actor_payload(self, ctx: RunContext, plan: Plan) -> dict:
        s = self.settings(ctx)
        return {
            "backbone": backbone_config(ctx.cfg),
            "root": str(plan.root),
            "sampler": sampler_settings(ctx.cfg),
            "dtype": s.get("dtype", "float16"),
            "num_gpus": float(s.get("num_gpus", 0)),
            "torch_threads": int(s.get("num_cpus", 1)),
        }

    def verify(self, plan: Plan, item: WorkItem, record: dict) -> bool:
        try:
            array = feat.FeatureCache(plan.root).read(item.payload["grid"], item.payload["tap"], item.payload["row"])
        except Exception:
            return False
        return feat.array_checksum(array) == record["checksum"]


# --------------------------------------------------------------------------- actor side


def setup_actor(payload: dict) -> dict:
    """Build the backbone once per actor (GPU when this actor was given one)."""
    import torch
    from safetensors.torch import load_file

    from vidihand.backbone import build_backbone

    torch.set_num_threads(max(1, payload["torch_threads"]))
    device = "cuda" if payload["num_gpus"] > 0 and torch.cuda.is_available() else "cpu"
    backbone = build_backbone(payload["backbone"], device=device)
    prompt = load_file(str(Path(payload["root"]) / feat.PROMPT))["prompt_embeds"]
    return {"backbone": backbone, "prompt": prompt, "sampler": payload["sampler"], "dtype": payload["dtype"]}


def extract_item(context: dict, payload: dict) -> dict:
    """The segments of one payload, each with all its missing taps in one pass; then ONE
    completion record for every (segment, tap) written. A segment that fails does not stop the
    others: theirs are recorded, and the error names the failed ones (they are redone on rerun)."""
    store = seg.SegmentStore(payload["segments_root"])
    cache = feat.FeatureCache(payload["root"])
    entries, errors, seconds = [], [], 0.0
    for segment in payload["segments"]:
        try:
            done, took = extract_segment(context, store, cache, payload["grid"], segment)
        except Exception as exc:  # noqa: BLE001 — one segment's failure is reported, the others go on
            if len(payload["segments"]) == 1:
                raise
            errors.append(f"{segment['segment_id']}: {type(exc).__name__}: {exc}")
            continue
        entries += done
        seconds += took
    record_done_many(payload, payload["root"], entries)
    if errors:
        raise RuntimeError(
            f"{len(errors)} of {len(payload['segments'])} segment(s) failed (the others are complete): "
            + "; ".join(errors)
        )
    return {"taps": sorted({feat.split_item_id(e["item"])[1] for e in entries}), "extract_seconds": seconds}


def extract_segment(context: dict, store, cache, grid: str, segment: dict) -> tuple[list[dict], float]:
    """One segment: its frames through the backbone, every asked tap captured in one pass, each
    tap's shard written whole and fsynced. Returns its record entries (checksum, grid/row, the
    shard file's stamp) and the seconds the backbone took."""
    from vidihand.backbone import extract_features
    from vidihand.backbone.cast import cast_report, to_cache_array

    frames = store.read_segment(segment["segment_grid"], segment["row"])
    started = time.perf_counter()
    activations = extract_features(  # sampling pass, or a backbone-comparison mode (vidihand/backbone/modes.py)
        context["backbone"],
        frames,
        segment["segment_id"],
        context["prompt"],
        segment["taps"],
        sampler=context["sampler"],
    )
    seconds = time.perf_counter() - started
    entries = []
    for tap, tensor in activations.items():
        cast = cast_report(tensor, context["dtype"], f"extract: {segment['segment_id']} {tap}")  # fp16 overflow
        checksum = cache.write(grid, tap, segment["row"], to_cache_array(tensor, context["dtype"]))
        entries.append(
            records.entry(
                feat.item_id(segment["segment_id"], tap),
                checksum,
                {"grid": grid, "row": segment["row"], "cast": cast},
                cache.shard_stamps(grid, tap, segment["row"]),
            )
        )
    return entries, seconds


register(ExtractStage())
