"""Relative path options are made absolute in the driver (pipeline/paths.py), so that a worker on
another node, in another working directory, reads and writes the folders the user meant."""

from __future__ import annotations

import sys
from pathlib import Path

from pipeline import cli
from pipeline.config import load_config
from pipeline.paths import absolute


def test_every_path_option_is_absolute_and_nothing_else_changes(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    cfg = load_config(
        [
            "paths.root=runs/x",
            "dataset=video",
            "dataset.kwargs.inputs=[clips,/abs/take.mp4]",
            "hand_model=mano",
            "hand_model.path='~/mano'",  # quoted: Hydra's grammar has no bare ~
            "backbone=wan2_1_vace_1_3b",
            "backbone.path=models/wan",
            "extract.vace_checkpoint=ft/vace.safetensors",
            "infer.inputs=[v.mp4,frames]",
            "infer.model=runs/x/model/L15_s34",
            "infer.output=out",
            "evaluate.ground_truth=gt.parquet",
            "evaluate.predictions=pred.parquet",
            "evaluate.cameras=cams.parquet",
            "evaluate.output=eval",
            "+evaluate.compare.HaMeR=hamer.parquet",
            "finetune.phases.mesh.init_from=ft/joint.safetensors",
        ]
    )
    here = str(tmp_path)
    assert cfg["paths"]["root"] == f"{here}/runs/x"
    assert cfg["dataset"]["kwargs"]["inputs"] == [f"{here}/clips", "/abs/take.mp4"]
    assert cfg["hand_model"]["path"] == f"{here}/home/mano"
    assert cfg["backbone"]["path"] == f"{here}/models/wan"
    assert cfg["extract"]["vace_checkpoint"] == f"{here}/ft/vace.safetensors"
    assert cfg["infer"]["inputs"] == [f"{here}/v.mp4", f"{here}/frames"]
    assert cfg["infer"]["model"] == f"{here}/runs/x/model/L15_s34" and cfg["infer"]["output"] == f"{here}/out"
    for key, name in (("ground_truth", "gt"), ("predictions", "pred"), ("cameras", "cams")):
        assert cfg["evaluate"][key] == f"{here}/{name}.parquet"
    assert cfg["evaluate"]["output"] == f"{here}/eval"
    assert cfg["evaluate"]["compare"] == {"HaMeR": f"{here}/hamer.parquet"}
    assert cfg["finetune"]["phases"]["mesh"]["init_from"] == f"{here}/ft/joint.safetensors"
    # Not paths: a phase name, unset options, names and numbers stay as they are.
    assert load_config([])["finetune"]["phases"]["mesh"]["init_from"] == "joint"
    assert cfg["backbone"]["vace_checkpoint"] is None and cfg["dataset"]["name"] == "video"
    assert cfg["decoder"]["tap"] == "L15_s34" and cfg["ray"]["address"] is None


def test_dataset_roots_and_interpolated_paths_of_every_part(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    here = str(tmp_path)
    mix = load_config(
        [
            "dataset=mix",
            "paths.datasets.arctic=data/arctic",
            "paths.datasets.hot3d=data/hot3d",
            "hand_model=mano",
            "hand_model.path=mano",
        ]
    )
    arctic, hot3d = mix["dataset"]["parts"]["arctic"], mix["dataset"]["parts"]["hot3d"]
    assert arctic["root"] == arctic["kwargs"]["root"] == f"{here}/data/arctic"
    assert hot3d["kwargs"]["root"] == f"{here}/data/hot3d"
    assert arctic["kwargs"]["hand_model_path"] == hot3d["kwargs"]["hand_model_path"] == f"{here}/mano"
    demo = load_config([])  # paths.root and the synthetic hand model under it
    assert demo["paths"]["root"] == f"{here}/runs/synthetic"
    hand_model = f"{here}/runs/synthetic/hand_model"
    assert demo["hand_model"]["path"] == demo["dataset"]["kwargs"]["hand_model_path"] == hand_model
    unset = load_config(["hand_model=mano", "dataset=video"])  # `???` is left for pipeline/settings.py to name
    assert unset["hand_model"]["path"] == "???" and unset["dataset"]["kwargs"]["inputs"] == "???"
    assert absolute(None) is None and absolute("s3://bucket/x") == "s3://bucket/x"


def test_the_cli_hands_every_job_absolute_paths(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    seen = []
    monkeypatch.setattr(cli, "run_job", lambda cfg: seen.append(cfg) or 0)
    monkeypatch.setattr(cli, "status_job", lambda cfg: seen.append(cfg) or 0)
    monkeypatch.setattr(sys, "argv", ["python -m pipeline"])
    assert cli.main(["run", "stage=decode", "paths.root=rel/run", "dataset=video", "dataset.kwargs.inputs=[c]"]) == 0
    assert cli.main(["status", "paths.root=rel/run"]) == 0
    assert [cfg["paths"]["root"] for cfg in seen] == [str(tmp_path / "rel" / "run")] * 2
    assert seen[0]["dataset"]["kwargs"]["inputs"] == [str(Path(tmp_path) / "c")]
