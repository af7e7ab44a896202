"""The ablation tables from fixture run trees: entries read back from the artifacts, the rows, the
best-per-column marks and the published rows against hand-computed values, the layer × step grid."""

from __future__ import annotations

import json

import pytest

from cache_schema import artifact as art
from cache_schema.layout import RunLayout
from pipeline.report import write_ablation_report
from vidihand.evaluation import ablation_tables as at
from vidihand.evaluation.published import published_ablation

JOINT_MESH = {"backbone": {"vace_checkpoint_sha256": "ab" * 32}}


def make_root(root, taps: dict, features=None, decoder=None, losses=None, phases=("joint", "mesh"), num_steps=10):
    """A run tree holding just what `report` reads: the feature cache's and each decoder's
    artifact.json, the fine-tune phases' result files and each tap's metrics.json."""
    layout = RunLayout(root)
    features = JOINT_MESH if features is None else features
    art.open_or_create(layout.features, "feature_cache", 1, {"sampler": {"num_steps": num_steps}, **features})
    for phase in phases:
        folder = layout.finetune_phase(phase)
        folder.mkdir(parents=True)
        (folder / "result.json").write_text("{}")
    for tap, (facc, mpjpe, epe, jitter) in taps.items():
        inputs = {"tap": tap, "decoder": {"preset": "tiny", **(decoder or {})}, "train": {"losses": losses or {}}}
        art.open_or_create(layout.decoder(tap), "decoder_checkpoint", 1, inputs)
        out = layout.evaluation(tap)
        out.mkdir(parents=True)
        metrics = {"facc": facc, "mpjpe_p": mpjpe, "epe_p": epe, "jitter": jitter, "f1": 0.5}
        (out / "metrics.json").write_text(json.dumps(metrics))


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    base = tmp_path_factory.mktemp("ablation")
    make_root(
        base / "main",
        {
            "L8_s7": (0.90, 30.0, 20.0, 5.0),
            "L15_s7": (0.95, 25.0, 15.0, 4.0),
            "L22_s7": (0.93, 27.0, 14.0, 3.0),
            "L15_s3": (0.91, 26.0, 16.0, 4.5),
            "L15_s5": (0.92, 24.0, 17.0, 4.2),
            "L8_s3": (0.85, 33.0, 22.0, 6.0),
        },
    )
    make_root(base / "seed1", {"L15_s7": (0.97, 27.0, 13.0, 4.0)})  # the same run, another seed: averaged
    make_root(base / "fusion", {"L15_s7": (0.94, 23.0, 16.0, 3.5)}, decoder={"fusion": False})
    make_root(base / "acc", {"L15_s7": (0.92, 26.0, 15.0, 6.0)}, losses={"disable": ["acc"]})
    make_root(base / "mse", {"L15_s7": (0.95, 26.0, 15.5, 4.0)}, losses={"rotation_loss": "mse"})
    make_root(base / "t2v", {"L15_s7": (0.80, 40.0, 30.0, 3.0)}, features={"extraction": "noised_latents"}, phases=())
    roots = [str(base / n) for n in ("main", "seed1", "fusion", "acc", "mse", "t2v")]
    cfg = {
        "paths": {"root": str(base / "main")},
        "dataset": {"name": "synthetic"},
        "backbone": {"default_taps": ["L15_s7"]},
        "report": {"roots": roots, "reference_tap": None, "output": str(base / "out")},
    }
    assert write_ablation_report(cfg) == 0
    out = base / "out"
    return json.loads((out / "ablation.json").read_text()), (out / "ablation.md").read_text(), out


def rows(body, table):
    return [(r["label"], r["n"], [round(r["metrics"][c], 6) for c in at.ABLATION_COLUMNS]) for r in body[table]["rows"]]


def test_layer_and_step_tables(report):
    body, _, _ = report
    tables = body["tables"]
    assert body["main_backbone"] == "Joint+Mesh overlay"
    assert rows(tables, "layer") == [
        ("L8", 1, [0.90, 30.0, 20.0, 5.0]),
        ("L15", 2, [0.96, 26.0, 14.0, 4.0]),  # (0.95 + 0.97) / 2, (25 + 27) / 2, (15 + 13) / 2
        ("L22", 1, [0.93, 27.0, 14.0, 3.0]),
    ]
    assert tables["layer"]["best"] == {"facc": [1], "mpjpe_p": [1], "epe_p": [1, 2], "jitter": [2]}
    assert rows(tables, "step") == [
        ("τ ≈ 0.3 (s3)", 1, [0.91, 26.0, 16.0, 4.5]),
        ("τ ≈ 0.5 (s5)", 1, [0.92, 24.0, 17.0, 4.2]),
        ("τ ≈ 0.7 (s7)", 2, [0.96, 26.0, 14.0, 4.0]),
    ]
    assert tables["step"]["best"] == {"facc": [2], "mpjpe_p": [1], "epe_p": [2], "jitter": [2]}


def test_backbone_decoder_and_loss_tables(report):
    tables = report[0]["tables"]
    assert rows(tables, "backbone") == [
        ("Pretrained T2V", 1, [0.80, 40.0, 30.0, 3.0]),
        ("Joint+Mesh overlay", 2, [0.96, 26.0, 14.0, 4.0]),
    ]
    assert tables["backbone"]["best"] == {"facc": [1], "mpjpe_p": [1], "epe_p": [1], "jitter": [0]}
    assert rows(tables, "decoder") == [
        ("w/o Hand-Joint Fusion", 1, [0.94, 23.0, 16.0, 3.5]),
        ("Full decoder", 2, [0.96, 26.0, 14.0, 4.0]),
    ]
    assert tables["decoder"]["best"] == {"facc": [1], "mpjpe_p": [0], "epe_p": [1], "jitter": [0]}
    assert rows(tables, "loss") == [
        ("w/o geodesic", 1, [0.95, 26.0, 15.5, 4.0]),
        ("w/o accel. smooth", 1, [0.92, 26.0, 15.0, 6.0]),
        ("Full design", 2, [0.96, 26.0, 14.0, 4.0]),
    ]
    # Ties are all bold, as in the paper.
    assert tables["loss"]["best"] == {"facc": [2], "mpjpe_p": [0, 1, 2], "epe_p": [2], "jitter": [0, 2]}


def test_markdown_rows_and_published_rows(report):
    _, markdown, _ = report
    assert "| L15 (mean of 2) | this run (synthetic) | **0.9600** | **26.00** | **14.00** | 4.00 |" in markdown
    assert "| L22 | this run (synthetic) | 0.9300 | 27.00 | **14.00** | **3.00** |" in markdown
    # The paper's rows, labelled published, with the paper's own bold.
    assert "| L15 | published (paper) | **0.9979** | **20.59** | **11.93** | **3.42** |" in markdown
    assert "| τ ≈ 0.3 | published (paper) | 0.9967 | 20.93 | 11.95 | **3.39** |" in markdown
    assert "| τ ≈ 0.5 | published (paper) | 0.9970 | 20.73 | 12.13 | **3.39** |" in markdown
    assert "| w/o Mixed-Projection solve | published (paper) | 0.9767 | **20.26** | 16.26 | 2.86 |" in markdown
    assert "| w/o ray-space PE | published (paper) | 0.9829 | 21.52 | 12.36 | **2.84** |" in markdown
    assert "| w/o shape cons. | published (paper) | **0.9979** | 20.71 | 12.01 | 3.50 |" in markdown
    assert "| Pretrained T2V | published (paper) | 0.9932 | 21.64 | 15.15 | **3.14** |" in markdown
    assert "| DINOv3 | published (paper) | 0.9852 | 24.46 | 18.93 | 14.14 |" in markdown
    assert markdown.count("published (paper) |") == 4 + 4 + 6 + 5 + 6
    assert "ViDiHand paper, Tab. layer-ablation" in markdown


def test_published_numbers_are_the_papers():
    # Spot checks against vidihand.tex (tab:layer-ablation, tab:data-ablation, tab:loss-ablation-main).
    assert published_ablation("layer")[29] == {"facc": 0.9972, "mpjpe_p": 24.46, "epe_p": 14.29, "jitter": 3.73}
    assert published_ablation("backbone")["Randomly initialized"]["jitter"] == 14.68
    assert published_ablation("loss")["acc"] == {"facc": 0.9479, "mpjpe_p": 21.10, "epe_p": 11.84, "jitter": 3.88}
    best = at.best_per_column(at.published_rows("decoder"))
    assert best == {"facc": {4}, "mpjpe_p": {3}, "epe_p": {4}, "jitter": {0}}


def test_heatmap_has_one_cell_per_layer_and_step(report):
    body, markdown, out = report
    grids = {g["column"]: g for g in body["heatmaps"]}
    assert set(grids) == {"mpjpe_p", "facc"}
    grid = grids["mpjpe_p"]
    assert grid["layers"] == [8, 15, 22] and grid["steps"] == [3, 5, 7]
    assert grid["taus"] == pytest.approx([0.3, 0.5, 0.7])
    assert grid["values"] == [[33.0, None, 30.0], [26.0, 24.0, 26.0], [None, None, 27.0]]
    assert grids["facc"]["values"][1] == pytest.approx([0.91, 0.92, 0.96])
    assert (out / "ablation_heatmap.png").stat().st_size > 0 and (out / "ablation_tables.png").stat().st_size > 0
    assert "ablation_heatmap.png" in markdown


def test_no_heatmap_for_one_axis_only():
    entries = [
        at.AblationEntry(f"e{layer}", layer, 7, 10, "Joint+Mesh overlay", (), (), {"facc": 0.9, "mpjpe_p": 20.0})
        for layer in (8, 15)
    ]
    assert at.layer_step_grid(entries, "mpjpe_p") is None
    tables = at.ablation_tables(entries, 15, 7)
    assert set(tables) == {"layer", "step", "backbone", "decoder", "loss"}
    assert [r.label for r in tables["layer"]] == ["L8", "L15"]


def test_no_evaluation_is_a_clear_error(tmp_path):
    from pipeline.errors import PipelineError

    (tmp_path / "empty").mkdir()
    cfg = {"paths": {"root": str(tmp_path / "empty")}, "backbone": {"default_taps": ["L15_s7"]}, "report": {}}
    with pytest.raises(PipelineError, match="no finished evaluation"):
        write_ablation_report(cfg)
