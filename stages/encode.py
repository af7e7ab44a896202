"""`encode`: segment store + overlay targets → latent cache (docs/architecture.md §2) on a pool of VAE actors.

Per training segment: the normalised VAE latents of the input clip (the reactive half of its VACE
context) and of each overlay target kind it has (the flow-matching x0). Per grid, once: the
inactive half of the context (the VAE of an all-zero clip). Fine-tuning then never runs the VAE.
Actors load only the VAE; each writes its segment's chunks and then its completion record.

Where the overlay targets come from is `encode.targets`:
- `render` (default): the actor draws them in memory from the segment's frames and ground truth
  with the very function `render` uses (stages/common.py: segment_overlays), so the x0 latents
  are bit-identical to encoding a lossless `targets/` store, and no `targets/` store is needed
  (render's ~78 MB per segment and kind, lossless at 480x672x81, is never written). Drawing costs
  ~20 ms per frame and kind on one core (benchmarks/render.py) against a VAE pass per kind
  anyway, and needs no read of a second store: cheaper in bytes and in I/O, and not subject to
  the targets codec's loss.
- `store`: read `targets/{kind}` as `render` wrote them (needs stage=render first).
The provenance records which path made the bytes (`targets`: render settings, or the store's provenance).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import pyarrow as pa

from cache_schema import artifact as art
from cache_schema import latents as lat
from cache_schema import layout
from cache_schema import segments as seg
from cache_schema.targets import drawn_kinds
from pipeline.actor_setup import actor_resources, configure_actor
from pipeline.context import RunContext
from pipeline.identity import hand_model_hash, vae_identity, with_recorded_weights
from pipeline.stage import ItemizedStage, PipelineError, Plan, StageStatus, WorkItem, record_done, register
from stages.common import (
    ensure_prompt_embedding,
    finetune_enabled,
    hand_model_folder,
    hand_model_here,
    hand_model_source,
    segment_overlays,
    stage_group,
)
from vidihand.conventions import PATCH_SIZE, latent_size

log = logging.getLogger("pipeline.encode")


TARGET_SOURCES = ("render", "store")


def targets_source(cfg: dict) -> str:
    """`encode.targets`: `render` (draw the overlay targets in memory) or `store` (read targets/)."""
    value = str(stage_group(cfg, "encode", ("targets",))["targets"])
    if value not in TARGET_SOURCES:
        raise PipelineError(f"encode.targets={value!r}: use one of {list(TARGET_SOURCES)}")
    return value


def latent_dtype(cfg: dict) -> str:
    """`encode.dtype`, else the dataset's `storage.latents` default (conf/dataset/*.yaml), else float32."""
    value = stage_group(cfg, "encode", ("dtype",))["dtype"]
    value = value or ((cfg.get("dataset") or {}).get("storage") or {}).get("latents")
    value = str(value or "float32")
    if value not in lat.DTYPES:
        raise PipelineError(f"encode.dtype={value!r}: use one of {list(lat.DTYPES)}")
    return value


def latent_grid(segment_grid: str) -> str:
    """Segment grid `T×H_pad×W_pad` → latent grid `F_lat×H/8×W/8`."""
    t, h, w = seg.parse_grid(segment_grid)
    return lat.grid_name(*latent_size(t, h, w))


@dataclass(frozen=True)
class EncodeSettings:
    """conf/stages/encode.yaml, read once per call (`stage_group`: a missing key is named), with
    `render.alpha` (the in-memory targets are drawn as render draws them)."""

    kinds: list[str]  # overlay target kinds to encode
    splits: list[str] | None  # None: every split
    targets: str  # render | store (targets_source)
    dtype: str  # the latents' storage dtype, the dataset's default applied (latent_dtype)
    num_cpus: float  # per actor: its torch threads
    num_gpus: float  # per actor
    alpha: float  # render.alpha: the overlay opacity

    @classmethod
    def from_config(cls, cfg: dict) -> EncodeSettings:
        g = stage_group(cfg, "encode", ("kinds", "splits", "num_cpus", "num_gpus"))
        alpha = float(stage_group(cfg, "render", ("alpha",))["alpha"])
        kinds = list(g["kinds"])
        return cls(kinds, g["splits"], targets_source(cfg), latent_dtype(cfg), g["num_cpus"], g["num_gpus"], alpha)


class EncodeStage(ItemizedStage):
    object_store = True  # its data files go through cache_schema/storage/ (docs/object_storage.md)
    name = "encode"
    upstream = ("decode", "render")
    description = "VAE latents of the input clips and overlay targets, for fine-tuning"
    work_fn = "stages.encode:encode_item"
    actor_setup = "stages.encode:setup_actor"

    def upstream_for(self, ctx: RunContext) -> tuple[str, ...]:
        if not finetune_enabled(ctx.cfg):
            return ()
        return self.upstream if targets_source(ctx.cfg) == "store" else ("decode",)

    def config_problems(self, ctx: RunContext, running: frozenset[str]) -> list[str]:
        """A target source or latent dtype that does not exist (known before `decode` runs)."""
        if not finetune_enabled(ctx.cfg):
            return []
        found = []
        for check in (targets_source, latent_dtype):
            try:
                check(ctx.cfg)
            except PipelineError as exc:
                found.append(str(exc))
        return found

    def status(self, ctx: RunContext) -> StageStatus:
        if not finetune_enabled(ctx.cfg):
            return StageStatus("complete", detail="not needed (finetune.enabled=false)")
        return super().status(ctx)

    def run(self, ctx: RunContext, runtime) -> int:
        if not finetune_enabled(ctx.cfg):
            print("encode: skipped (finetune.enabled=false: nothing reads the latent cache)")
            return 0
        return super().run(ctx, runtime)

    def plan(self, ctx: RunContext) -> Plan:
        s = EncodeSettings.from_config(ctx.cfg)
        kinds, splits, source = s.kinds, s.splits, s.targets
        in_memory = source == "render"
        seg_root, tgt_root = ctx.layout.segments, ctx.layout.targets
        seg_meta = art.read_meta(seg_root)
        tgt_meta = None if in_memory else art.read_meta(tgt_root)
        items, rows, grids = [], [], {}
        if seg_meta is not None and (in_memory or tgt_meta is not None) and (seg_root / seg.INDEX).exists():
            store = seg.SegmentStore(seg_root)
            cameras = {r["segment_id"]: r for r in store.cameras().to_pylist()}
            for grid, count in seg_meta.extra.get("grids", {}).items():
                grids[latent_grid(grid)] = int(count)
            used = set()
            if not in_memory:  # which kinds render drew, per segment: one pass over its completion index
                drawn = {
                    kind: set(ids.to_pylist())
                    for kind, ids in drawn_kinds(art.completion_index(tgt_root), sorted(cameras)).items()
                }
            for sid, (grid, row) in sorted(store.index().items()):
                cam = cameras[sid]
                if splits and cam["split"] not in splits:
                    continue
                if in_memory:  # the worker draws what the labels allow (mesh needs every hand's vertices)
                    have = list(kinds)
                else:
                    have = [k for k in kinds if sid in drawn.get(k, ())]
                if not have:
                    continue
                used.add(latent_grid(grid))
                rows.append(
                    {
                        "segment_id": sid,
                        "grid": latent_grid(grid),
                        "row": row,
                        "dataset": cam["dataset"],
                        "split": cam["split"],
                        "kinds": have,
                    }
                )
                items.append(
                    WorkItem(
                        sid,
                        {"segment_id": sid, "segment_grid": grid, "grid": latent_grid(grid), "row": row, "kinds": have},
                    )
                )
            shard = int(seg_meta.extra.get("shard_segments", 1))
            if shard > 1:  # one item per shard of the segment store's rows: one latent shard file per array
                items = group_by_shard(items, shard)
            for grid in sorted(used):
                t, h, w = next(seg.parse_grid(g) for g in seg_meta.extra["grids"] if latent_grid(g) == grid)
                items.append(
                    WorkItem(
                        lat.inactive_item_id(grid),
                        {"inactive": True, "grid": grid, "row": 0, "shape": [t, h, w], "kinds": []},
                    )
                )
        bb = dict(ctx.cfg["backbone"])
        if in_memory:
            folder = hand_model_folder(ctx.cfg) if "mesh" in kinds else None
            targets = {  # what determines the in-memory targets' pixels, beside the segment store
                "path": "render",
                "schema": layout.TARGETS.name,
                "version": layout.TARGETS.version,
                "alpha": s.alpha,
                "hand_model_sha256": hand_model_hash(folder) if folder else None,
            }
        else:
            targets = tgt_meta.provenance if tgt_meta else None
        provenance = {
            "schema": layout.LATENTS.name,
            "version": layout.LATENTS.version,
            "vae": ctx.once(("vae_identity", art.stable_hash(bb)), lambda: vae_identity(bb)),
            "segments": seg_meta.provenance if seg_meta else None,
            "targets": targets,
            "kinds": sorted(kinds),
            "splits": sorted(splits) if splits else None,
            "dtype": s.dtype,
        }
        index = pa.Table.from_pylist(rows, schema=lat.INDEX_SCHEMA)
        return Plan(
            ctx.layout.latents,
            layout.LATENTS,
            provenance,
            items,
            meta={
                "grids": grids,
                "kinds": kinds,
                "targets": source,
                "shard_segments": int(seg_meta.extra.get("shard_segments", 1)) if seg_meta else 1,
            },
            # on an object store the URL, which each worker stages on its own node (hand_model_here)
            data={"index": index, "hand_model": hand_model_source(ctx.cfg) if in_memory and folder else None},
        )

    def prepare(self, ctx: RunContext, plan: Plan) -> None:
        cache = lat.LatentCache(plan.root)
        cache.create_arrays(plan.meta["grids"], plan.meta["kinds"], latent_dtype(ctx.cfg), plan.meta["shard_segments"])
        if plan.meta["targets"] == "store":  # in memory, a segment's kinds are known once it is encoded: finalize
            cache.write_index(plan.data["index"])
        ensure_prompt_embedding(ctx.cfg["backbone"], plan.root / lat.PROMPT)

    def payloads(self, ctx: RunContext, plan: Plan, todo: list[WorkItem]) -> list[dict]:
        common = {
            "root": str(plan.root),
            "segments_root": str(ctx.layout.segments),
            "targets_root": str(ctx.layout.targets),
            "targets": plan.meta["targets"],
            "hand_model": plan.data.get("hand_model"),
            "alpha": EncodeSettings.from_config(ctx.cfg).alpha,
        }
        return [dict(it.payload, item_id=it.item_id, **common) for it in todo]

    def actor_payload(self, ctx: RunContext, plan: Plan) -> dict:
        s = EncodeSettings.from_config(ctx.cfg)
        bb = dict(ctx.cfg["backbone"])
        patch = (bb.get("transformer") or {}).get("patch_size") or list(PATCH_SIZE)
        identity = ctx.once(("vae_identity", art.stable_hash(bb)), lambda: vae_identity(bb))
        bb = with_recorded_weights(bb, identity)
        return {"backbone": bb, "patch_size": list(patch), **actor_resources(s.num_cpus, s.num_gpus)}

    def verify(self, plan: Plan, item: WorkItem, record: dict) -> bool:
        try:
            cache, info = lat.LatentCache(plan.root), record.get("info") or {}
            if "members" in item.payload:
                drawn = info.get("segments", {})
                sums = {
                    m["segment_id"]: _checksum(cache, dict(m, kinds=drawn.get(m["segment_id"], [])))
                    for m in item.payload["members"]
                }
                return art.stable_hash(sums) == record["checksum"]
            kinds = info.get("kinds", item.payload["kinds"])  # what the worker drew
            return _checksum(cache, dict(item.payload, kinds=kinds)) == record["checksum"]
        except Exception:
            return False

    def finalize(self, ctx: RunContext, plan: Plan, complete: list[WorkItem]) -> None:
        if plan.meta["targets"] == "store":
            return  # the index was written at prepare time from render's records
        drawn: dict[str, list] = {}  # segment -> kinds its complete record promises
        for it in complete:
            info = (art.read_done(plan.root, it.item_id) or {}).get("info", {})
            if "members" in it.payload:
                drawn.update(info.get("segments", {}))
            elif not it.payload.get("inactive"):
                drawn[it.item_id] = info.get("kinds", [])
        rows = []
        for row in plan.data["index"].to_pylist():
            if row["segment_id"] in drawn:
                rows.append(dict(row, kinds=[k for k in row["kinds"] if k in drawn[row["segment_id"]]]))
        lat.LatentCache(plan.root).write_index(pa.Table.from_pylist(rows, schema=lat.INDEX_SCHEMA))


def group_by_shard(items: list[WorkItem], shard: int) -> list[WorkItem]:
    """Segment items -> one item per (latent grid, shard of `shard` rows); the segment store's rows
    are aligned to its shards (stages/decode.py), so the latent shards line up with them and no two
    items share one."""
    groups: dict[tuple[str, int], list[WorkItem]] = {}
    for item in items:
        groups.setdefault((item.payload["grid"], item.payload["row"] // shard), []).append(item)
    out = []
    for (grid, index), members in sorted(groups.items()):
        payload = {
            "grid": grid,
            "segment_grid": members[0].payload["segment_grid"],
            "kinds": sorted({k for m in members for k in m.payload["kinds"]}),
            "members": [m.payload for m in members],
        }
        out.append(WorkItem(f"shard:{grid}:{index * shard:09d}", payload))
    return out


def _names(payload: dict) -> list[str]:
    return [lat.INACTIVE] if payload.get("inactive") else [lat.CONTROL, *payload["kinds"]]


def _checksum(cache: lat.LatentCache, payload: dict) -> str:
    return art.stable_hash(
        {n: lat.array_checksum(cache.read(payload["grid"], n, payload["row"])) for n in _names(payload)}
    )


# --------------------------------------------------------------------------- actor side


def setup_actor(payload: dict):
    """Load the VAE once per actor (GPU when this actor was given one)."""
    from vidihand.backbone.vae import LatentEncoder, load_vae

    return LatentEncoder(load_vae(payload["backbone"], device=configure_actor(payload)), payload["patch_size"])


def encode_item(encoder, payload: dict) -> dict:
    """One segment's control + target latents (or one grid's inactive half, or one shard's
    segments, written in one zarr write per array); record last."""
    cache = lat.LatentCache(payload["root"])
    if "members" in payload:
        return _encode_shard(encoder, cache, payload)
    grid, row = payload["grid"], payload["row"]
    if payload.get("inactive"):
        sums = {lat.INACTIVE: cache.write(grid, lat.INACTIVE, 0, encoder.inactive(*payload["shape"]))}
    else:
        latents = _segment_latents(encoder, payload, row)
        sums = {name: cache.write(grid, name, row, value) for name, value in latents.items()}
    kinds = [k for k in payload["kinds"] if k in sums]
    info = {"grid": grid, "row": row, "kinds": kinds}
    files = cache.stamps(grid, sorted(sums), [0 if payload.get("inactive") else row])  # cheap resume check
    record_done(payload, payload["root"], payload["item_id"], art.stable_hash(sums), info, files)
    return {"latents": sorted(sums)}


def _encode_shard(encoder, cache: lat.LatentCache, payload: dict) -> dict:
    by_name: dict[str, dict[int, object]] = {}
    drawn = {}
    for member in payload["members"]:
        latents = _segment_latents(encoder, dict(payload, **member), member["row"])
        drawn[member["segment_id"]] = [k for k in member["kinds"] if k in latents]
        for name, value in latents.items():
            by_name.setdefault(name, {})[member["row"]] = value
    row_sums = {name: cache.write_rows(payload["grid"], name, values) for name, values in by_name.items()}
    sums = {
        m["segment_id"]: art.stable_hash({n: row_sums[n][m["row"]] for n in [lat.CONTROL, *drawn[m["segment_id"]]]})
        for m in payload["members"]
    }
    info = {"grid": payload["grid"], "segments": drawn}
    files = cache.stamps(payload["grid"], sorted(by_name), [m["row"] for m in payload["members"]])
    record_done(payload, payload["root"], payload["item_id"], art.stable_hash(sums), info, files)
    return {"latents": sorted(by_name), "segments": len(sums)}


def _segment_latents(encoder, payload: dict, row: int) -> dict:
    """{control | kind: [16, F, H, W] float32} of one segment (the kinds its labels allow)."""
    store = seg.SegmentStore(payload["segments_root"])
    frames = store.read_segment(payload["segment_grid"], row)
    out = {lat.CONTROL: encoder.latents(frames)}
    if payload.get("targets", "store") == "render":
        drawn = segment_overlays(
            store,
            payload["segment_id"],
            payload["segment_grid"],
            row,
            payload["kinds"],
            hand_model_here(payload["hand_model"]),
            payload["alpha"],
            frames=frames,
        )
    else:
        drawn = {
            kind: seg.SegmentStore(layout.target_kind(payload["targets_root"], kind)).read_segment(
                payload["segment_grid"], row
            )
            for kind in payload["kinds"]
        }
    for kind in payload["kinds"]:
        if kind in drawn:
            out[kind] = encoder.latents(drawn[kind])
    return out


register(EncodeStage())
