"""`extract`: segment store → feature cache (docs/architecture.md §2) on a pool of backbone actors.

Work items are (segment, tap) pairs, so adding a tap to an existing cache computes only the
new pairs. The missing taps of one segment are captured together in one sampling pass (the
pass stops at the last tap's step, and its last transformer call at the deepest layer still
needed). Each actor loads the backbone once. A payload is the missing work of ONE feature
shard (`extract.shard_segments` consecutive rows of a grid): the actor streams each segment's
activations into that shard's file per tap as soon as its pass ends (one segment in memory),
puts the files in place when the shard is whole and writes one completion record for all of
it; only a small manifest returns to the driver.
"""

from __future__ import annotations

import logging
import time
from collections import defaultdict
from dataclasses import dataclass

import pyarrow as pa
import pyarrow.compute as pc

from cache_schema import artifact as art
from cache_schema import features as feat
from cache_schema import layout, records
from cache_schema import segments as seg
from cache_schema.storage import StorageError, location
from pipeline.actor_setup import actor_resources, configure_actor
from pipeline.context import RunContext
from pipeline.identity import backbone_identity, with_recorded_weights
from pipeline.stage import ItemizedStage, PipelineError, Plan, WorkItem, record_done_many, register
from stages.common import (
    ensure_prompt_embedding,
    final_vace_checkpoint,
    finetune_enabled,
    group_values,
    sampler_settings,
    schedule_problems,
    tap_names,
    unknown_datasets,
)
from vidihand.conventions import WAN_NUM_LAYERS, token_grid

log = logging.getLogger("pipeline.extract")


@dataclass(frozen=True)
class ExtractSettings:
    """conf/stages/extract.yaml's keys the stage itself reads, once per call (`stage_group`: a
    missing key is named). `taps`, `sampler` and `vace_checkpoint` are read by stages/common.py,
    as the stages downstream read them."""

    dtype: str  # the cache's storage dtype (vidihand/backbone/cast.py)
    codec: str  # none | zstd
    splits: list[str] | None  # None: every split
    datasets: list[str] | None  # None: every dataset
    # Segments per feature shard file, and so per payload (one actor call, one completion record).
    # A kill loses at most this many segments per actor (on a GPU about a minute each at
    # 81x480x672); the files of a run shrink k-fold (1 M segments, one tap: 125 k shard files and
    # 125 k records instead of 1 M of each); a shard is k x 81 MB (650 MB at k = 8), a size
    # parallel file systems serve well, and the loader still reads one segment with one request.
    shard_segments: int
    num_cpus: float  # per actor: its torch threads
    num_gpus: float  # per actor

    @classmethod
    def from_config(cls, cfg: dict) -> ExtractSettings:
        v = group_values(cls, cfg, "extract")
        return cls(**v | {"shard_segments": int(v["shard_segments"])})  # validated >= 1 by pipeline/settings.py


def feature_grid(segment_grid: str) -> str:
    """Segment grid `T×H_pad×W_pad` → feature grid `F_lat×H_pat×W_pat` (docs/conventions.md)."""
    t, h, w = seg.parse_grid(segment_grid)
    return feat.grid_name(*token_grid(t, h, w))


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
    object_store = True  # its data files go through cache_schema/storage/ (docs/object_storage.md)
    name = "extract"
    upstream = ("decode", "finetune")  # every possible input (for the DAG order); upstream_for: this config's
    description = "backbone activations at the configured taps → feature cache"
    work_fn = "stages.extract:extract_item"
    actor_setup = "stages.extract:setup_actor"

    def upstream_for(self, ctx: RunContext) -> tuple[str, ...]:
        return ("decode", "finetune") if finetune_applies(ctx.cfg) else ("decode",)

    def config_problems(self, ctx: RunContext, running: frozenset[str]) -> list[str]:
        """Taps the sampling schedule does not reach (an `s34` tap on the 10-step tiny backbone) and
        datasets to extract that the run does not hold: known before `decode` runs."""
        cfg = ctx.cfg
        key = "extract.taps" if (cfg.get("extract") or {}).get("taps") else "backbone.default_taps"
        found = schedule_problems(cfg, f"{key}=[{','.join(tap_names(cfg))}]", tap_names(cfg))
        problem = unknown_datasets("extract.datasets", ExtractSettings.from_config(cfg).datasets, cfg)
        return found + ([problem] if problem else [])

    def input_problems(self, ctx: RunContext, running: frozenset[str]) -> list[str]:
        """An explicit VACE checkpoint that is not there (the ablation presets read the main run's)."""
        cfg = ctx.cfg
        ckpt = explicit_vace_checkpoint(cfg)
        key = (
            "extract.vace_checkpoint"
            if (cfg.get("extract") or {}).get("vace_checkpoint")
            else "backbone.vace_checkpoint"
        )
        try:
            if ckpt is None or location(ckpt).is_file():  # a local file or an object on a store
                return []
        except StorageError as exc:  # a URL of a scheme the storage layer does not take (http://)
            return [f"{key}: {exc}"]
        return [
            f"{key}={ckpt}: no such file; give a fine-tuned VACE branch (a phase's vace.safetensors). The "
            "ablation presets read the main run's Stage 1b: run experiment=vidihand_paper first (up to "
            "stage=finetune is enough), or point extract.vace_checkpoint at that run's finetune/mesh/vace.safetensors"
        ]

    def _identity(self, ctx: RunContext) -> dict:
        """The backbone's identity (hashes its weights: once per run)."""
        bb = backbone_config(ctx.cfg)
        return ctx.once(("backbone_identity", art.stable_hash(bb)), lambda: backbone_identity(bb))

    def plan(self, ctx: RunContext) -> Plan:
        from vidihand.backbone import SamplerSettings, extraction_provenance, parse_taps, schedule_provenance

        cfg = ctx.cfg
        s = ExtractSettings.from_config(cfg)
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
            keep = pc.is_in(split, value_set=pa.array(list(s.splits), pa.string())) if s.splits else None
            if s.datasets:  # e.g. [arctic, hot3d]: a train-only EgoDex is never extracted
                of_dataset = pc.is_in(
                    cameras.column("dataset").take(at), value_set=pa.array(list(s.datasets), pa.string())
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
            "dtype": s.dtype,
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
        s = ExtractSettings.from_config(ctx.cfg)
        cache = feat.FeatureCache(plan.root)
        had_taps = (plan.root / feat.FEATURES).exists() and cache.taps()
        ident = self._identity(ctx)
        config = ident.get("transformer_config") or ident["configs"]["transformer"]
        channels = int(config["num_attention_heads"]) * int(config["attention_head_dim"])
        k = s.shard_segments
        new = cache.create_arrays(plan.meta["grids"], plan.meta["taps"], channels, s.dtype, s.codec, k)
        if cache.attrs().get("shard_segments", 1) != k:
            log.info(
                "extract: the cache at %s keeps its %s segment(s) per shard (extract.shard_segments=%s applies "
                "to a new cache)",
                plan.root,
                cache.attrs().get("shard_segments", 1),
                k,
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
        """One payload per feature shard with missing work: its segments (consecutive rows of one
        grid) with their missing taps, all written by one actor call under ONE completion record,
        so a run of N segments makes about N / k shard files per tap and N / k record files.

        `keep` lists, per tap, the planned segments of the shard that are complete (with their
        recorded checksum): a shard rewritten for some of its segments (a failed one, damage found
        by verify) copies those byte for byte and records them again with the new file's stamp."""
        k = feat.FeatureCache(plan.root).attrs().get("shard_segments", 1)
        by_shard: dict[tuple[str, int], dict[str, dict]] = defaultdict(dict)
        for item in todo:
            p = item.payload
            segments = by_shard[(p["grid"], p["row"] // k)]
            entry = segments.setdefault(
                p["segment_id"],
                {
                    "segment_id": p["segment_id"],
                    "segment_grid": p["segment_grid"],
                    "row": p["row"],
                    "item_ids": [],
                    "taps": [],
                },
            )
            entry["item_ids"].append(item.item_id)
            entry["taps"].append(p["tap"])
        todo_ids = {item.item_id for item in todo}
        rewritten = {key: {t for s in segments.values() for t in s["taps"]} for key, segments in by_shard.items()}
        keep: dict[tuple[str, int], dict[str, list]] = defaultdict(lambda: defaultdict(list))
        index = None
        for item in plan.items:  # the complete neighbours, in the shard files being rewritten
            p = item.payload
            key = (p["grid"], p["row"] // k)
            if p["tap"] in rewritten.get(key, ()) and item.item_id not in todo_ids:
                if index is None:
                    index = art.completion_index(plan.root)
                row = index.find(item.item_id)
                record = index.record(row) if row >= 0 else {"info": {}, "checksum": None}
                keep[key][p["tap"]].append(
                    [p["segment_id"], p["row"], record["checksum"], {"cast": record["info"].get("cast")}]
                )
        out = []
        for (grid, shard), segments in sorted(by_shard.items()):
            group = sorted(segments.values(), key=lambda x: x["row"])
            name = group[0]["segment_id"] + (f"+{len(group) - 1}" if len(group) > 1 else "")
            out.append(
                {
                    "item_id": name,
                    "grid": grid,
                    "shard": shard,
                    "segments": group,
                    "keep": {tap: rows for tap, rows in sorted(keep[(grid, shard)].items())},
                    "root": str(plan.root),
                    "segments_root": str(ctx.layout.segments),
                }
            )
        return out

    def actor_payload(self, ctx: RunContext, plan: Plan) -> dict:
        s = ExtractSettings.from_config(ctx.cfg)
        return {
            "backbone": with_recorded_weights(backbone_config(ctx.cfg), self._identity(ctx)),
            "root": str(plan.root),
            "sampler": sampler_settings(ctx.cfg),
            "dtype": s.dtype,
            **actor_resources(s.num_cpus, s.num_gpus),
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
    from vidihand.backbone import build_backbone
    from vidihand.training.checkpoint import read_safetensors

    backbone = build_backbone(payload["backbone"], device=configure_actor(payload))
    prompt = read_safetensors(location(payload["root"]) / feat.PROMPT)["prompt_embeds"]  # either storage
    return {"backbone": backbone, "prompt": prompt, "sampler": payload["sampler"], "dtype": payload["dtype"]}


def extract_item(context: dict, payload: dict) -> dict:
    """The missing work of one feature shard: each segment's frames through the backbone (all its
    missing taps in one pass), streamed into the shard's file per tap; the files put in place
    when the shard is whole; then ONE completion record. A segment that fails does not stop the
    others: theirs are recorded, and the error names the failed ones (a rerun redoes them and
    copies the rest of the shard)."""
    store = seg.SegmentStore(payload["segments_root"])
    cache = feat.FeatureCache(payload["root"])
    grid, shard = payload["grid"], int(payload["shard"])
    taps = sorted({tap for segment in payload["segments"] for tap in segment["taps"]})
    writers = {tap: cache.writer(grid, tap, shard) for tap in taps}
    done: dict[str, list[tuple[str, int, str, dict]]] = {tap: [] for tap in taps}  # tap -> (item, row, sum, info)
    errors, seconds = [], 0.0
    try:
        for segment in payload["segments"]:
            try:
                seconds += extract_segment(context, store, cache, grid, segment, writers, done)
            except Exception as exc:  # noqa: BLE001 — one segment's failure is reported, the others go on
                if len(payload["segments"]) == 1:
                    raise
                errors.append(f"{segment['segment_id']}: {type(exc).__name__}: {exc}")
        redo = {tap: {s["row"] for s in payload["segments"] if tap in s["taps"]} for tap in taps}
        kept = {}
        for tap, writer in writers.items():
            # Every other row of the shard now in place is kept: the complete planned ones (recorded
            # again below) and rows this plan does not cover (another dataset filter's).
            kept[tap] = set(writer.keep_rows_from_existing([r for r in writer.rows if r not in redo[tap]]))
            writer.commit()
    except BaseException:
        for writer in writers.values():
            writer.abort()
        raise
    entries = []
    for tap, writer in writers.items():
        stamps = [records.stamp(payload["root"], writer.path)]
        for item, row, checksum, info in done[tap]:
            entries.append(records.entry(item, checksum, {"grid": grid, "row": row, **info}, stamps))
        for sid, row, recorded, info in payload["keep"].get(tap, []):
            # Recorded again only if the copy reads back as its record promised: a row that rotted
            # unseen keeps its old record, whose stale stamp sends it to full verification next run.
            if row in kept[tap] and feat.array_checksum(cache.read(grid, tap, row)) == recorded:
                entries.append(
                    records.entry(feat.item_id(sid, tap), recorded, {"grid": grid, "row": row, **info}, stamps)
                )
    record_done_many(payload, payload["root"], entries)
    if errors:
        raise RuntimeError(
            f"{len(errors)} of {len(payload['segments'])} segment(s) failed (the others are complete): "
            + "; ".join(errors)
        )
    return {"taps": taps, "extract_seconds": seconds}


def extract_segment(context: dict, store, cache, grid: str, segment: dict, writers: dict, done: dict) -> float:
    """One segment: its frames through the backbone, every asked tap captured in one pass, each
    tap's activation appended to its shard writer. Adds (item, row, checksum, info) per tap to
    `done`; returns the seconds the backbone took."""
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
    finished = []
    for tap, tensor in activations.items():
        cast = cast_report(tensor, context["dtype"], f"extract: {segment['segment_id']} {tap}")  # fp16 overflow
        array = cache.check_row(grid, tap, to_cache_array(tensor, context["dtype"]))
        finished.append((tap, array, cast))
    for tap, array, cast in finished:  # all taps or none: a segment is in the shard whole
        writers[tap].add_row(segment["row"], array.transpose(1, 0, 2, 3))
        done[tap].append(
            (feat.item_id(segment["segment_id"], tap), segment["row"], feat.array_checksum(array), {"cast": cast})
        )
    return seconds


register(ExtractStage())
