"""The evaluate stage through the CLI on explicit tables (any method's predictions)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from helpers import run_cli

from cache_schema import tables
from vidihand.hands.mano import load_hand_models
from vidihand.hands.synthetic import write_synthetic_mano


@pytest.fixture(scope="module")
def scored_case(tmp_path_factory):
    folder = tmp_path_factory.mktemp("eval")
    mano = write_synthetic_mano(folder / "mano", seed=0)
    models = load_hand_models(mano)
    cams = tables.cameras_table(
        [
            dict(
                segment_id="synthetic/s/000000",
                dataset="synthetic",
                sequence="s",
                start_frame=0,
                num_frames=5,
                fps=30,
                width=160,
                height=128,
                fx=150,
                fy=150,
                cx=80,
                cy=64,
                split="test",
            )
        ]
    )
    rows = {
        k: [] for k in ("segment_id", "frame", "side", "joints3d", "vertices", "global_orient", "hand_pose", "betas")
    }
    for frame in range(5):
        for side, x in (("left", -0.08), ("right", 0.08)):
            out = models[side](
                torch.eye(3)[None].double(), torch.eye(3).expand(1, 15, 3, 3).double(), torch.zeros(1, 10).double()
            )
            transl = np.array([x, 0.0, 0.5 + 0.01 * frame])
            rows["segment_id"].append("synthetic/s/000000")
            rows["frame"].append(frame)
            rows["side"].append(side)
            rows["joints3d"].append(out.joints[0].numpy() + transl)
            rows["vertices"].append(out.vertices[0].numpy() + transl)
            rows["global_orient"].append(np.eye(3))
            rows["hand_pose"].append(np.tile(np.eye(3), (15, 1, 1)))
            rows["betas"].append(np.zeros(10))
    gt = tables.hands_table(**rows)
    tables.write_table(cams, folder / "cameras.parquet")
    tables.write_table(gt, folder / "gt.parquet")
    # A method that misses the right hand in frame 4 and is otherwise perfect.
    keep = [i for i in range(gt.num_rows) if not (rows["frame"][i] == 4 and rows["side"][i] == "right")]
    tables.write_table(gt.take(keep), folder / "pred.parquet")
    return folder, mano


def _args(folder, mano, pred="pred.parquet", *extra):
    return [
        "run",
        "stage=evaluate",
        f"evaluate.ground_truth={folder / 'gt.parquet'}",
        f"evaluate.predictions={folder / pred}",
        f"evaluate.cameras={folder / 'cameras.parquet'}",
        "hand_model=mano",
        f"hand_model.path={mano}",
        f"evaluate.output={folder / 'out'}",
        f"paths.root={folder / 'runs'}",
        *extra,
    ]


def test_scores_any_methods_table_and_writes_the_report(scored_case):
    folder, mano = scored_case
    result = run_cli(*_args(folder, mano, "pred.parquet", "evaluate.dataset_name=arctic"))
    assert result.returncode == 0, result.stderr
    metrics = json.loads((folder / "out" / "metrics.json").read_text())
    assert (metrics["tp"], metrics["fn"], metrics["fp"], metrics["frames"]) == (9, 1, 0, 5)
    assert metrics["recall"] == pytest.approx(0.9) and metrics["precision"] == 1.0
    assert metrics["facc"] == pytest.approx(4 / 5)
    assert metrics["per_side"]["left"]["f1"] == 1.0
    # The one FN is charged the canonical placeholder: its wrist is at the camera origin.
    ct_missed = np.linalg.norm([0.08, 0.0, 0.54])
    assert metrics["ct_p"] == pytest.approx(ct_missed / 10, rel=1e-5)
    report = (folder / "out" / "report.md").read_text()
    assert "published" in report and "ViDiHand" in report
    assert sorted(p.name for p in (folder / "out").glob("*.png"))


def test_bad_prediction_table_is_a_clear_error(scored_case):
    folder, mano = scored_case
    bad = tables.read_hands(folder / "pred.parquet")
    sides = bad.column("side").to_pylist()
    sides[3] = "middle"
    bad = bad.set_column(bad.schema.get_field_index("side"), "side", [sides])
    tables.write_table(bad, folder / "bad.parquet")
    result = run_cli(*_args(folder, mano, "bad.parquet"))
    assert result.returncode == 2
    assert "bad.parquet: row 3" in result.stderr and "unknown side 'middle'" in result.stderr


def test_compares_other_methods_beside_ours(scored_case):
    folder, mano = scored_case
    out = folder / "compared"
    result = run_cli(
        *_args(
            folder, mano, "pred.parquet", f"evaluate.output={out}", f"+evaluate.compare.Oracle={folder / 'gt.parquet'}"
        )
    )
    assert result.returncode == 0, result.stderr
    comparison = json.loads((out / "comparison.json").read_text())
    ours, oracle = comparison["metrics"]["ViDiHand (ours)"], comparison["metrics"]["Oracle"]
    assert (ours["tp"], ours["fn"]) == (9, 1) and (oracle["tp"], oracle["fn"], oracle["fp"]) == (10, 0, 0)
    assert comparison["per_side_f1"]["Oracle"] == {"left": 1.0, "right": 1.0, "total": 1.0}
    (pair,) = comparison["co_predicted"]
    assert (pair["a"], pair["b"], pair["samples"]) == ("Oracle", "ViDiHand (ours)", 9)
    assert pair["a_metrics"]["mpjpe"] == pytest.approx(0.0, abs=1e-6) == pair["b_metrics"]["mpjpe"]
    assert "Oracle" in (out / "comparison.md").read_text()
    # Our own metrics are the same as without the comparison.
    assert json.loads((out / "metrics.json").read_text())["tp"] == 9
