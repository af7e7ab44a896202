"""`predict`: a trained decoder over a split's cached features → a predictions `hands` table.

Per segment, on a pool of actors that load the decoder once: every frame and both slots become
rows (score = sigmoid of the visibility logit; the evaluator drops rows with score ≤ 0.5),
with camera-frame joints and vertices from the hand model and the regressed MANO parameters.
The result, `predictions/{tap}/hands.parquet`, is what `evaluate` scores.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq

from cache_schema import artifact as art
from cache_schema import features as feat
from cache_schema import predictions as preds
from cache_schema import tables
from pipeline.runtime import maybe_crash_after_data
from pipeline.stage import PipelineError, Plan, Stage, WorkItem, register
from stages.common import hand_model_folder
from stages.train_decoder import RESULT_FILE, decoder_dir

SIDES = ("left", "right")  # decoder slot order (DESIGN.md §3)


def predictions_dir(cfg: dict) -> Path:
    return Path(cfg["paths"]["root"]) / preds.DIR / cfg["decoder"]["tap"]


class PredictStage(Stage):
    name = "predict"
    upstream = ("train_decoder",)
    description = "run the trained decoder on a split and write a predictions hands table"
    work_fn = "stages.predict:predict_item"
    actor_setup = "stages.predict:setup_actor"

    def predictions_path(self, cfg: dict) -> Path:
        return predictions_dir(cfg) / preds.HANDS

    def plan(self, cfg: dict) -> Plan:
        from vidihand.training import latest_checkpoint

        s = self.settings(cfg)
        tap = cfg["decoder"]["tap"]
        froot = Path(cfg["paths"]["root"]) / "features"
        ddir = decoder_dir(cfg)
        checkpoint = latest_checkpoint(ddir)
        items = []
        if (froot / feat.INDEX).exists():
            index = feat.FeatureCache(froot).index()
            index = index.filter(pc.equal(index.column("split"), s.get("split", "test")))
            for row in index.to_pylist():
                items.append(
                    WorkItem(
                        row["segment_id"], {"segment_id": row["segment_id"], "grid": row["grid"], "row": row["row"]}
                    )
                )
        result = json.loads((ddir / RESULT_FILE).read_text()) if (ddir / RESULT_FILE).exists() else {}
        provenance = {
            "schema": preds.SCHEMA,
            "version": preds.VERSION,
            "tap": tap,
            "split": s.get("split", "test"),
            "decoder": result.get("provenance"),
            "checkpoint_sha256": art.file_sha256(checkpoint / "model.safetensors") if checkpoint else None,
        }
        return Plan(
            predictions_dir(cfg),
            preds.SCHEMA,
            preds.VERSION,
            provenance,
            items,
            {"checkpoint": str(checkpoint) if checkpoint else None},
        )

    def actor_payload(self, cfg: dict, plan: Plan) -> dict:
        if not plan.extra["checkpoint"]:
            raise PipelineError(
                f"no trained decoder in {decoder_dir(cfg)}; run python -m pipeline run stage=train_decoder"
            )
        artifact = art.read_meta(decoder_dir(cfg))
        return {
            "checkpoint": plan.extra["checkpoint"],
            "decoder": artifact.provenance_inputs["decoder"],
            "hand_model": str(hand_model_folder(cfg)),
            "num_gpus": float(self.settings(cfg).get("num_gpus", 0)),
            "torch_threads": int(self.settings(cfg).get("num_cpus", 1)),
        }

    def payloads(self, cfg: dict, plan: Plan, todo: list[WorkItem]) -> list[dict]:
        common = {
            "root": str(plan.root),
            "features_root": str(Path(cfg["paths"]["root"]) / "features"),
            "segments_root": str(Path(cfg["paths"]["root"]) / "segments"),
            "tap": cfg["decoder"]["tap"],
        }
        return [dict(it.payload, item_id=it.item_id, **common) for it in todo]

    def verify(self, plan: Plan, item: WorkItem, record: dict) -> bool:
        path = plan.root / preds.ITEMS_DIR / art.item_filename(item.item_id).replace(".json", ".parquet")
        return path.exists() and art.file_sha256(path) == record["checksum"]

    def finalize(self, cfg: dict, plan: Plan, complete: list[WorkItem]) -> None:
        import pyarrow as pa

        parts = [
            pq.read_table(plan.root / preds.ITEMS_DIR / art.item_filename(it.item_id).replace(".json", ".parquet"))
            for it in complete
        ]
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
    from vidihand.hands.mano import load_hand_models
    from vidihand.training import load_decoder_weights

    torch.set_num_threads(max(1, payload["torch_threads"]))
    device = torch.device("cuda" if payload["num_gpus"] > 0 and torch.cuda.is_available() else "cpu")
    model = HandDecoder(DecoderConfig.from_dict(payload["decoder"]), load_hand_models(payload["hand_model"]))
    load_decoder_weights(model, Path(payload["checkpoint"]))
    return {"model": model.to(device).eval(), "device": device}


def predict_item(context: dict, payload: dict) -> dict:
    import torch

    from cache_schema.segments import SegmentStore

    sid = payload["segment_id"]
    camera = _camera(SegmentStore(payload["segments_root"]), sid)
    features = feat.FeatureCache(payload["features_root"]).read(payload["grid"], payload["tap"], payload["row"])
    device = context["device"]
    x = torch.from_numpy(features.astype(np.float32))[None].to(device)
    K = torch.tensor([[camera["fx"], camera["fy"], camera["cx"], camera["cy"]]], dtype=torch.float32, device=device)
    size = torch.tensor([[camera["width"], camera["height"]]], dtype=torch.float32, device=device)
    with torch.no_grad():
        out = context["model"](x, K, int(camera["num_frames"]), image_size=size)
    t = out.vis_logit.shape[1]
    score = torch.sigmoid(out.vis_logit[0]).cpu().numpy()  # [T, 2]
    rows = {
        k: []
        for k in ("segment_id", "frame", "side", "score", "joints3d", "vertices", "global_orient", "hand_pose", "betas")
    }
    arrays = {
        k: getattr(out, k)[0].float().cpu().numpy()
        for k in ("joints3d", "vertices", "global_orient", "hand_pose", "betas")
    }
    for frame in range(t):
        for slot, side in enumerate(SIDES):
            rows["segment_id"].append(sid)
            rows["frame"].append(frame)
            rows["side"].append(side)
            rows["score"].append(float(score[frame, slot]))
            for k, v in arrays.items():
                rows[k].append(v[frame, slot])
    table = tables.hands_table(**rows)
    path = Path(payload["root"]) / preds.ITEMS_DIR / art.item_filename(sid).replace(".json", ".parquet")
    tables.write_table(table, path)
    maybe_crash_after_data(sid)
    art.write_done(payload["root"], payload["item_id"], art.file_sha256(path))
    return {"rows": table.num_rows}


def _camera(store, sid: str) -> dict:
    cams = store.cameras()
    return cams.filter(pc.equal(cams.column("segment_id"), sid)).to_pylist()[0]


register(PredictStage())
