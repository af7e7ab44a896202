"""`predict`: a trained decoder over a split's cached features → a predictions `hands` table.

Per segment, on a pool of actors that load the decoder once: every frame and both slots become
rows (score = sigmoid of the visibility logit; the evaluator drops rows with score ≤ 0.5),
with camera-frame joints and vertices from the hand model and the regressed MANO parameters.
The result, `predictions/{tap}/hands.parquet`, is what `evaluate` scores.

With `data.cache_dir` set, each actor reads features through its node's cache of whole shard
files (cache_schema/node_cache.py), as train_decoder's loader does: a shard is fetched once per
node instead of one ranged read per segment, and the features, so the predictions, are the same
bytes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import pyarrow as pa
import pyarrow.compute as pc

from cache_schema import artifact as art
from cache_schema import features as feat
from cache_schema import layout, records, tables
from cache_schema import predictions as preds
from cache_schema import segments as seg
from cache_schema.checkpoints import MODEL_FILE
from cache_schema.storage import location, stage_tree
from pipeline.actor_setup import actor_resources, configure_actor
from pipeline.context import RunContext
from pipeline.stage import ItemizedStage, PipelineError, Plan, WorkItem, record_done, register
from stages.common import group_values, hand_model_source, node_cache_settings, split_problems, unknown_datasets
from vidihand.inference import decoder_hands


@dataclass(frozen=True)
class PredictSettings:
    """conf/stages/predict.yaml, read once per call (`stage_group`: a missing key is named)."""

    split: str  # which split's features to decode
    datasets: list[str] | None  # None: every dataset in the cache
    num_cpus: float  # per actor: its torch threads
    num_gpus: float  # per actor

    @classmethod
    def from_config(cls, cfg: dict) -> PredictSettings:
        return cls(**group_values(cls, cfg, "predict"))


class PredictStage(ItemizedStage):
    object_store = True  # its data files go through cache_schema/storage/ (docs/object_storage.md)
    name = "predict"
    upstream = ("train_decoder",)
    description = "run the trained decoder on a split and write a predictions hands table"
    work_fn = "stages.predict:predict_item"
    actor_setup = "stages.predict:setup_actor"

    def config_problems(self, ctx: RunContext, running: frozenset[str]) -> list[str]:
        """`predict.datasets` naming a dataset whose features this run will not hold, or one with no
        segment of `predict.split` (EgoDex is train-only: it is never a test set)."""
        cfg, s = ctx.cfg, PredictSettings.from_config(ctx.cfg)
        problem = unknown_datasets(
            "predict.datasets", s.datasets, cfg, within=(cfg.get("extract") or {}).get("datasets")
        )
        if problem:
            return [problem]
        return split_problems("predict.datasets", s.datasets, str(s.split), cfg)

    def plan(self, ctx: RunContext) -> Plan:
        from vidihand.training import latest_checkpoint

        s = PredictSettings.from_config(ctx.cfg)
        tap = ctx.cfg["decoder"]["tap"]
        froot = ctx.layout.features
        ddir = ctx.layout.decoder(tap)
        checkpoint = latest_checkpoint(ddir)
        items = []
        if (froot / feat.INDEX).exists():
            index = feat.FeatureCache(froot).index()
            index = index.filter(pc.equal(index.column("split"), s.split))
            datasets = s.datasets
            if datasets:  # predict.datasets: only these datasets' segments (the cameras table names them)
                cams = seg.SegmentStore(ctx.layout.segments).cameras()
                keep = cams.filter(pc.is_in(cams.column("dataset"), value_set=pa.array(list(datasets))))
                index = index.filter(pc.is_in(index.column("segment_id"), value_set=keep.column("segment_id")))
            for row in index.to_pylist():
                items.append(
                    WorkItem(
                        row["segment_id"], {"segment_id": row["segment_id"], "grid": row["grid"], "row": row["row"]}
                    )
                )
        result_file = ddir / layout.RESULT_FILE
        result = json.loads(result_file.read_text()) if result_file.exists() else {}
        provenance = {
            "schema": layout.PREDICTIONS.name,
            "version": layout.PREDICTIONS.version,
            "tap": tap,
            "split": s.split,
            "decoder": result.get("provenance"),
            "checkpoint_sha256": art.file_sha256(checkpoint / MODEL_FILE) if checkpoint else None,
        }
        if s.datasets:  # only then, so that an unfiltered run keeps its provenance
            provenance["datasets"] = sorted(s.datasets)
        return Plan(
            ctx.layout.predictions(tap),
            layout.PREDICTIONS,
            provenance,
            items,
            data={"checkpoint": str(checkpoint) if checkpoint else None, "decoder_dir": ddir},
        )

    def actor_payload(self, ctx: RunContext, plan: Plan) -> dict:
        if not plan.data["checkpoint"]:
            raise PipelineError(
                f"no trained decoder in {plan.data['decoder_dir']}; run python -m pipeline run stage=train_decoder"
            )
        artifact = art.read_meta(plan.data["decoder_dir"])
        s = PredictSettings.from_config(ctx.cfg)
        return {
            "checkpoint": plan.data["checkpoint"],
            "decoder": artifact.provenance_inputs["decoder"],
            "hand_model": hand_model_source(ctx.cfg),
            **actor_resources(s.num_cpus, s.num_gpus),
            "features_root": str(ctx.layout.features),
            "node_cache": node_cache_settings(ctx.cfg),  # not provenance: the features are the same bytes
        }

    def payloads(self, ctx: RunContext, plan: Plan, todo: list[WorkItem]) -> list[dict]:
        common = {
            "root": str(plan.root),
            "features_root": str(ctx.layout.features),
            "segments_root": str(ctx.layout.segments),
            "tap": ctx.cfg["decoder"]["tap"],
        }
        return [dict(it.payload, item_id=it.item_id, **common) for it in todo]

    def verify(self, plan: Plan, item: WorkItem, record: dict) -> bool:
        path = preds.item_path(plan.root, item.item_id)
        return path.exists() and art.file_sha256(path) == record["checksum"]

    def finalize(self, ctx: RunContext, plan: Plan, complete: list[WorkItem]) -> None:
        parts = [tables.read_parquet(preds.item_path(plan.root, it.item_id)) for it in complete]
        table = (
            pa.concat_tables([tables.conform(p, tables.HANDS_SCHEMA, "predictions", "hands") for p in parts])
            if parts
            else tables.empty_hands_table()
        )
        tables.write_table(table, plan.root / preds.HANDS)


# --------------------------------------------------------------------------- actor side


def setup_actor(payload: dict) -> dict:
    import torch

    from vidihand.decoder import DecoderConfig, HandDecoder
    from vidihand.decoder.training import load_decoder_weights
    from vidihand.hands.mano import load_hand_models

    device = torch.device(configure_actor(payload))
    model = HandDecoder(
        DecoderConfig.from_dict(payload["decoder"]), load_hand_models(stage_tree(payload["hand_model"]))
    )
    load_decoder_weights(model, location(payload["checkpoint"]))  # a folder, or a bucket's step folder
    return {"model": model.to(device).eval(), "device": device, "node_cache": open_node_cache(payload), "readers": {}}


def open_node_cache(payload: dict):
    """The actor's node cache of the features' shard files (`data.cache_dir`), None without one.
    Opened here, on the actor's node: a relative cache_dir is under this node's scratch."""
    settings = payload.get("node_cache")
    if not settings:
        return None
    from cache_schema.node_cache import NodeCache

    return NodeCache.open(payload["features_root"], settings)


def _read_features(context: dict, payload: dict):
    """(one segment's features [C, F, H, W] as the cache stores them, the cache): through zarr in
    place, or, with a node cache, from this node's copy of the segment's shard file (`ShardReader`:
    the same array, tests/test_loader.py)."""
    import numpy as np

    cache = feat.FeatureCache(payload["features_root"])
    node_cache = context.get("node_cache")
    if node_cache is None:
        return cache.read(payload["grid"], payload["tap"], payload["row"]), cache
    from cache_schema.shards import ShardReader

    key = (payload["features_root"], payload["grid"], payload["tap"])
    reader = context["readers"].get(key)
    if reader is None:  # its shard indices are kept across the items this actor runs
        reader = context["readers"][key] = ShardReader(cache, payload["grid"], payload["tap"], node_cache)
    c, f, h, w = reader.shape
    out = np.empty((f, c, h, w), reader.dtype)
    reader.read_into(int(payload["row"]), out)
    return out.transpose(1, 0, 2, 3), cache


def predict_item(context: dict, payload: dict) -> dict:
    import torch

    sid = payload["segment_id"]
    camera = _camera(seg.SegmentStore(payload["segments_root"]), sid)
    from vidihand.backbone.cast import from_cache_array

    node_cache = context.get("node_cache")
    before = (node_cache.downloads, node_cache.hits) if node_cache is not None else None
    features, cache = _read_features(context, payload)
    device = context["device"]
    x = from_cache_array(features, cache.attrs().get("dtype", "float16")).float()[None].to(device)  # bf16: uint16 bits
    K = torch.tensor([[camera["fx"], camera["fy"], camera["cx"], camera["cy"]]], dtype=torch.float32, device=device)
    size = torch.tensor([[camera["width"], camera["height"]]], dtype=torch.float32, device=device)
    with torch.no_grad():
        out = context["model"](x, K, int(camera["num_frames"]), image_size=size)
    table = decoder_hands(out, sid, range(out.vis_logit.shape[1]))
    path = preds.item_path(payload["root"], sid)
    tables.write_table(table, path)
    record_done(
        payload,
        payload["root"],
        payload["item_id"],
        art.file_sha256(path),
        files=[records.stamp(payload["root"], path)],
    )
    manifest = {"rows": table.num_rows}
    if before is not None:  # the run record then says what each node fetched
        manifest["node_cache"] = {
            "folder": str(node_cache.folder),
            "downloads": node_cache.downloads - before[0],
            "hits": node_cache.hits - before[1],
        }
    return manifest


def _camera(store, sid: str) -> dict:
    cams = store.cameras()
    return cams.filter(pc.equal(cams.column("segment_id"), sid)).to_pylist()[0]


register(PredictStage())
