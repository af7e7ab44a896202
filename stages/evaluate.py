"""`evaluate`: score a predictions `hands` table → `metrics.json` + `report.md` + plots.

Two modes. With `evaluate.predictions` (and `ground_truth`, `cameras`) set, it scores any
method's table against any ground truth — nothing else in the pipeline is needed. Without
them it scores the `predict` stage's output on `evaluate.split` against the segment store.
One computation, no Ray: scoring a full test split takes seconds (benchmarks/evaluate.py).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from cache_schema import artifact as art
from cache_schema import tables
from cache_schema.segments import CAMERAS, HANDS
from pipeline.stage import REGISTRY, PipelineError, Stage, StageStatus, register
from stages.common import hand_model_folder, hand_model_hash

METRICS_FILE = "metrics.json"
REPORT_FILE = "report.md"


def _explicit(settings: dict) -> bool:
    return bool(settings.get("predictions"))


def _split_filter(cameras: pa.Table, hands: pa.Table, split: str) -> tuple[pa.Table, pa.Table]:
    cams = cameras.filter(pc.equal(cameras.column("split"), split))
    keep = pc.is_in(hands.column("segment_id"), value_set=cams.column("segment_id"))
    return cams, hands.filter(keep)


class EvaluateStage(Stage):
    name = "evaluate"
    upstream = ("predict",)
    description = "score predictions with the coverage-aware protocol; write metrics.json and report.md"

    def upstream_for(self, cfg: dict) -> tuple[str, ...]:
        return () if _explicit(self.settings(cfg)) else self.upstream

    def output_dir(self, cfg: dict) -> Path:
        out = self.settings(cfg).get("output")
        return Path(out) if out else Path(cfg["paths"]["root"]) / "evaluation" / cfg["decoder"]["tap"]

    def _inputs(self, cfg: dict) -> dict:
        """Paths of (ground truth, predictions, cameras), and the split to keep (None: all)."""
        s = self.settings(cfg)
        if _explicit(s):
            missing = [k for k in ("ground_truth", "cameras") if not s.get(k)]
            if missing:
                raise PipelineError(
                    f"evaluate.predictions is set, so evaluate.{' and evaluate.'.join(missing)} must be too"
                )
            return {
                "ground_truth": Path(s["ground_truth"]),
                "predictions": Path(s["predictions"]),
                "cameras": Path(s["cameras"]),
                "split": None,
            }
        if "predict" not in REGISTRY:
            raise PipelineError(
                "no predict stage in this checkout: pass evaluate.predictions=… "
                "evaluate.ground_truth=… evaluate.cameras=… to score a table"
            )
        seg_root = Path(cfg["paths"]["root"]) / "segments"
        return {
            "ground_truth": seg_root / HANDS,
            "cameras": seg_root / CAMERAS,
            "predictions": REGISTRY["predict"].predictions_path(cfg),
            "split": s.get("split", "test"),
        }

    def _provenance(self, cfg: dict, inputs: dict) -> dict:
        def digest(path: Path) -> str | None:
            return art.file_sha256(path) if path.exists() else None

        return {
            "inputs": {k: digest(v) for k, v in inputs.items() if isinstance(v, Path)},
            "split": inputs["split"],
            "protocol": "EVALUATION.md v1",
        }

    def status(self, cfg: dict) -> StageStatus:
        out = self.output_dir(cfg)
        try:
            inputs = self._inputs(cfg)
        except PipelineError as exc:
            return StageStatus("missing", 0, 1, str(exc))
        meta_path = out / METRICS_FILE
        if not meta_path.exists():
            return StageStatus("missing", 0, 1, str(out))
        recorded = json.loads(meta_path.read_text()).get("provenance")
        if recorded != art.stable_hash(self._provenance(cfg, inputs)):
            return StageStatus("stale", 0, 1, f"{out}: inputs changed since it was written")
        return StageStatus("complete", 1, 1, str(out))

    def run(self, cfg: dict, runtime) -> int:
        from vidihand.evaluation.metrics import evaluate_details, metrics_to_jsonable
        from vidihand.evaluation.report import write_report
        from vidihand.hands.mano import load_hand_models

        s = self.settings(cfg)
        inputs = self._inputs(cfg)
        cameras = tables.read_cameras(inputs["cameras"])
        ground_truth = tables.read_hands(inputs["ground_truth"], cameras=cameras, ground_truth=True)
        predictions = tables.read_hands(inputs["predictions"], cameras=cameras)
        if inputs["split"] is not None:
            cameras, ground_truth = _split_filter(cameras, ground_truth, inputs["split"])
            _, predictions = _split_filter(cameras, predictions, inputs["split"])
            if cameras.num_rows == 0:
                raise PipelineError(f"no segment of split {inputs['split']!r} in {inputs['cameras']}")
        folder = hand_model_folder(cfg)
        models = load_hand_models(folder)
        metrics, details = evaluate_details(ground_truth, predictions, cameras, models)
        # The floor any method must clear: predicting nothing, so that every on-screen hand is a
        # miss charged the canonical placeholder (EVALUATION.md §4).
        all_miss = evaluate_details(ground_truth, tables.empty_hands_table(), cameras, models)[0]
        out = self.output_dir(cfg)
        dataset_name = s.get("dataset_name") or cfg["dataset"].get("name", "")
        write_report(
            out, metrics, details, dataset_name, s.get("method_name", "ours"), int(s.get("timeline_segments", 4))
        )
        body = metrics_to_jsonable(metrics)
        body["reference_all_miss"] = metrics_to_jsonable(all_miss)
        body["provenance"] = art.stable_hash(self._provenance(cfg, inputs))
        body["hand_model_sha256"] = hand_model_hash(folder)
        art.atomic_write_text(out / METRICS_FILE, json.dumps(body, indent=1))
        print(f"evaluate: {_summary(metrics)} (tp={metrics['tp']} fn={metrics['fn']} fp={metrics['fp']}) -> {out}")
        print(f"evaluate: all-miss placeholder floor: {_summary(all_miss)}")
        return 0


def _summary(metrics: dict) -> str:
    cells = []
    for k in ("facc", "f1", "mpjpe_p", "pa_mpjpe_p", "epe_p", "go_p", "ct_p", "jitter"):
        v = metrics.get(k)
        cells.append(f"{k}={'n/a' if v is None or (isinstance(v, float) and not np.isfinite(v)) else f'{v:.4g}'}")
    return " ".join(cells)


register(EvaluateStage())
