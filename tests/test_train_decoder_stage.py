"""train_decoder on Ray Train (two CPU workers; kill and resume), then predict and evaluate,
through the CLI on a small synthetic cache."""

from __future__ import annotations

import json

import torch
from helpers import run_cli, with_overrides
from safetensors.torch import load_file
from trees import TREE, TREE_TAPS, copy_tree

from cache_schema import tables
from vidihand.training.checkpoint import latest_checkpoint

# The session's decode→extract tree (tests/trees.py), trained for 6 steps with a checkpoint every 2.
SMALL = with_overrides(TREE, "decoder.train.steps=6")


def weights(root):
    return load_file(str(latest_checkpoint(root / "decoders" / "L15_s2") / "model.safetensors"))


def test_two_worker_ddp_run_then_predict_and_evaluate(extracted_tree, tmp_path):
    root = copy_tree(extracted_tree, tmp_path, "ddp")
    trained = run_cli(
        "run", "stage=train_decoder", "train_decoder.num_workers=2", f"paths.root={root}", *SMALL, timeout=1200
    )
    assert trained.returncode == 0, trained.stdout + trained.stderr[-3000:]
    result = json.loads((root / "decoders" / "L15_s2" / "result.json").read_text())
    assert result["world_size"] == 2 and result["steps"] == 6
    assert (root / "decoders" / "L15_s2" / "tensorboard").is_dir()
    assert "| L15_s2 | 6 |" in (root / "decoders" / "summary.md").read_text()

    predicted = run_cli(
        "run", "stage=predict", "train_decoder.num_workers=2", f"paths.root={root}", *SMALL, timeout=1200
    )
    assert predicted.returncode == 0, predicted.stderr[-3000:]
    hands = tables.read_hands(root / "predictions" / "L15_s2" / "hands.parquet")
    cams = tables.read_cameras(root / "segments" / "cameras.parquet")
    test_segments = {c["segment_id"] for c in cams.to_pylist() if c["split"] == "test"}
    assert set(hands.column("segment_id").to_pylist()) == test_segments
    assert hands.num_rows == len(test_segments) * 9 * 2  # every frame, both slots, with a score

    scored = run_cli("run", "stage=evaluate", "train_decoder.num_workers=2", f"paths.root={root}", *SMALL, timeout=1200)
    assert scored.returncode == 0, scored.stderr[-3000:]
    metrics = json.loads((root / "evaluation" / "L15_s2" / "metrics.json").read_text())
    assert metrics["tp"] + metrics["fn"] > 0 and "reference_all_miss" in metrics
    status = run_cli("status", "train_decoder.num_workers=2", f"paths.root={root}", *SMALL, timeout=1200).stdout
    assert "train_decoder  complete" in status and "evaluate       complete" in status


def test_killed_training_resumes_at_its_step_with_identical_parameters(extracted_tree, tmp_path):
    straight = copy_tree(extracted_tree, tmp_path, "straight")
    assert run_cli("run", "stage=train_decoder", f"paths.root={straight}", *SMALL, timeout=1200).returncode == 0

    killed = copy_tree(extracted_tree, tmp_path, "killed")
    died = run_cli(
        "run", "stage=train_decoder", f"paths.root={killed}", *SMALL, "+faults.crash_at_step=4", timeout=1200
    )
    assert died.returncode != 0
    state = json.loads((latest_checkpoint(killed / "decoders" / "L15_s2") / "state.json").read_text())
    assert state["step"] == 4
    assert "partial 4 of 6" in run_cli("status", f"paths.root={killed}", *SMALL, timeout=1200).stdout
    resumed = run_cli("run", "stage=train_decoder", f"paths.root={killed}", *SMALL, timeout=1200)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    a, b = weights(straight), weights(killed)
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_datasets_filters_and_the_cast_report_of_each_extracted_item(extracted_tree, tmp_path):
    """extract/predict take `datasets` filters (a train-only dataset is never extracted), and every
    extracted (segment, tap) record carries its float16 cast report (issue 15, points 3 and 8)."""
    from cache_schema import artifact as art
    from pipeline.config import load_config
    from pipeline.context import RunContext
    from stages.extract import ExtractStage
    from stages.predict import PredictStage

    root = copy_tree(extracted_tree, tmp_path)  # a RunContext may write bookkeeping: never into the shared tree
    base = [f"paths.root={root}", *[a for a in SMALL if not a.startswith("ray.")]]

    def plan(stage, *extra):
        return stage.plan(RunContext(load_config([*base, *extra])))

    everything = plan(ExtractStage())
    assert len(everything.items) == 4 * len(TREE_TAPS)  # 4 segments x 3 taps
    assert plan(ExtractStage(), "extract.datasets=[egodex]").items == []
    assert len(plan(ExtractStage(), "extract.datasets=[synthetic]").items) == 4 * len(TREE_TAPS)
    assert plan(PredictStage(), "predict.datasets=[egodex]").items == []
    assert len(plan(PredictStage(), "predict.datasets=[synthetic]").items) == len(plan(PredictStage()).items) > 0
    for item in everything.items:
        cast = art.read_done(everything.root, item.item_id)["info"]["cast"]
        assert cast["dtype"] == "float16" and cast["overflow"] == 0 and len(cast["channel_max_abs"]) == 32


def test_ablation_switches_are_plain_overrides_and_their_defaults_keep_the_provenance():
    """conf/decoder/*.yaml spells out the ablation switches (no Hydra `+` needed) at the library's
    defaults; at those defaults they stay out of the decoder's provenance, so decoders trained
    before keep their identity, and a switch that is flipped enters it."""
    from pipeline.config import load_config
    from stages.train_decoder import _switch_defaults, decoder_config, train_settings
    from vidihand.decoder.switches import LOSS_SWITCHES, MODEL_SWITCHES

    model_defaults, loss_defaults = _switch_defaults()
    for preset in ("tiny", "paper"):
        cfg = load_config([f"decoder={preset}"])
        assert {k: cfg["decoder"]["model"][k] for k in MODEL_SWITCHES} == model_defaults, preset
        assert {k: cfg["decoder"]["train"]["losses"][k] for k in LOSS_SWITCHES} == loss_defaults, preset
    tiny = load_config([])
    assert decoder_config(tiny, 32) == {
        "preset": "tiny",
        "max_grid_hw": [16, 16],
        "max_latent_frames": 21,
        "in_channels": 32,
    }
    assert train_settings(tiny)["losses"] == {}
    assert decoder_config(load_config(["decoder=paper"]), 1536) == {"preset": "paper", "in_channels": 1536}
    ablated = load_config(
        ["decoder.model.ray_pe=false", "decoder.model.anchor_offset_rate=latent", "decoder.train.losses.disable=[acc]"]
    )
    assert (
        decoder_config(ablated, 32)["ray_pe"] is False and decoder_config(ablated, 32)["anchor_offset_rate"] == "latent"
    )
    assert train_settings(ablated)["losses"] == {"disable": ["acc"]}
    assert train_settings(load_config(["decoder.train.losses.rotation_loss=mse"]))["losses"] == {"rotation_loss": "mse"}
