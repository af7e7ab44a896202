"""The embedded default end to end through the real CLI (`python -m pipeline run`, stage=all),
at a reduced size: every stage completes, a rerun recomputes nothing, and status agrees."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pyarrow.parquet as pq
from helpers import run_cli

SMALL = [
    "dataset.kwargs.num_sequences=4",
    "dataset.kwargs.frames_per_sequence=17",
    "dataset.kwargs.width=96",
    "dataset.kwargs.height=64",
    "dataset.preprocess.height=64",
    "dataset.kwargs.test_fraction=0.25",
    "extract.sampler.num_steps=3",
    "extract.taps=[L15_s2]",
    "decoder.tap=L15_s2",
    "decoder.train.steps=10",
    "decoder.train.batch_size=2",
]


def test_stage_all_runs_every_stage_then_skips_them(tmp_path):
    root = tmp_path / "run"
    first = run_cli("run", f"paths.root={root}", *SMALL, timeout=1800)
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    metrics = json.loads((root / "evaluation" / "L15_s2" / "metrics.json").read_text())
    assert metrics["tp"] + metrics["fn"] > 0
    assert metrics["reference_all_miss"]["recall"] == 0.0
    assert (root / "evaluation" / "L15_s2" / "report.md").exists()
    bundle = json.loads((root / "model" / "L15_s2" / "bundle.json").read_text())  # stage=all ends by exporting
    assert "vace.safetensors" in bundle["files"] and bundle["backbone"]["vace_checkpoint_sha256"]

    # The bundle, fine-tuned VACE branch included, on a new video
    clip = tmp_path / "clip"
    clip.mkdir()
    for i in range(20):
        cv2.imwrite(str(clip / f"{i:03d}.png"), np.full((64, 80, 3), 10 * i, np.uint8))
    inferred = run_cli("run", "stage=infer", f"infer.inputs=[{clip}]", f"paths.root={root}", *SMALL)
    assert inferred.returncode == 0, inferred.stderr[-3000:]
    hands = pq.read_table(root / "infer" / "clip" / "hands.parquet")
    assert sorted(set(hands.column("frame").to_pylist())) == list(range(20))

    status = run_cli("status", f"paths.root={root}", *SMALL).stdout
    lines = [line for line in status.splitlines() if line.strip()]
    assert lines and all(" complete" in line for line in lines), status

    again = run_cli("run", f"paths.root={root}", *SMALL, timeout=1800)
    assert again.returncode == 0, again.stderr[-3000:]
    skipped = [line for line in again.stdout.splitlines() if line.endswith("complete, skipped")]
    assert len(skipped) == len(lines), again.stdout
