"""The README's and docs/' demo-scale commands, run as written through the real CLI, at a reduced
data size: `stage=all` completes every stage, `status` agrees, the demo bundle runs on the demo
clips, a rerun recomputes nothing, and the one-line layer sweep of docs/sweeps.md trains, scores
and exports one decoder per tap without two jobs colliding on an artifact.

Each command is looked up among the commands the documents show (tests/test_docs_commands.py
extracts them), so a command edited in the docs fails here until this test runs the new one. The
only thing appended is SIZE, which shrinks the synthetic data and the decoder's schedule; every
path is the command's own, relative to a fresh working directory.
"""

from __future__ import annotations

import json
import shlex
import subprocess
import sys

import pyarrow.parquet as pq
import pytest
from helpers import REDUCED_DEMO, REPO, run_cli
from test_docs_commands import ALL_COMMANDS

# Four-plus minutes of the demo's every stage, infer and a sweep replayed as documented: the e2e
# tier (make test-e2e, run by CI after make test). Each stage and command is also under test in
# make test's own files; this is the whole of them, verbatim.
pytestmark = [pytest.mark.e2e, pytest.mark.slow]

SIZE = REDUCED_DEMO
TAP = "L15_s7"  # the demo's tap (conf/backbone/tiny.yaml)
SWEEP_TAPS = ["L8_s7", "L15_s7"]


def documented(command: str) -> list[str]:
    """The arguments after `python -m pipeline` of a command the README or docs/ show verbatim."""
    shown = {" ".join(c.text.split()) for c in ALL_COMMANDS}
    assert command in shown, f"no document shows {command!r} any more: update this test with the docs"
    return shlex.split(command)[3:]


def test_the_documented_demo_commands_run_as_written(tmp_path):
    def cli(command: str, **kw):
        result = run_cli(*documented(command), *SIZE, cwd=tmp_path, timeout=1800, **kw)
        assert result.returncode == 0, command + "\n" + result.stdout[-3000:] + result.stderr[-3000:]
        return result

    root = tmp_path / "runs" / "synthetic"  # paths.root's default, relative to the working directory

    # `make demo`: every stage, in DAG order.
    cli("python -m pipeline run")
    metrics = json.loads((root / "evaluation" / TAP / "metrics.json").read_text())
    assert metrics["tp"] + metrics["fn"] > 0
    assert metrics["reference_all_miss"]["recall"] == 0.0
    assert (root / "evaluation" / TAP / "report.md").exists()
    bundle = json.loads((root / "model" / TAP / "bundle.json").read_text())  # stage=all ends by exporting
    assert "vace.safetensors" in bundle["files"] and bundle["backbone"]["vace_checkpoint_sha256"]

    status = cli("python -m pipeline status").stdout
    lines = [line for line in status.splitlines() if line.strip()]
    assert lines and all(" complete" in line for line in lines), status
    printed = cli("python -m pipeline run stage=decode --cfg job").stdout
    assert "stage: decode" in printed

    # The README's infer example: the demo bundle, fine-tuned VACE branch included, on the demo clips.
    made = subprocess.run(
        [sys.executable, "-m", "vidihand.sources.clips", "demo_data/clips"],
        cwd=tmp_path,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert made.returncode == 0, made.stderr
    clips = sorted(p.stem for p in (tmp_path / "demo_data" / "clips").glob("*.mp4"))
    assert clips
    cli(f"python -m pipeline run stage=infer infer.inputs=[demo_data/clips] infer.model=runs/synthetic/model/{TAP}")
    for name in clips:
        summary = json.loads((root / "infer" / name / "summary.json").read_text())
        frames = set(pq.read_table(root / "infer" / name / "hands.parquet").column("frame").to_pylist())
        assert frames == set(range(summary["frames"])), name  # every frame of every clip, once

    again = cli("python -m pipeline run")
    skipped = [line for line in again.stdout.splitlines() if line.endswith("complete, skipped")]
    assert len(skipped) == len(lines), again.stdout

    # docs/sweeps.md's one line: one stage=all job per tap, each with its own decoder, score and bundle.
    taps = ",".join(SWEEP_TAPS)
    cli(f"python -m pipeline run -m extract.taps=[{taps}] decoder.tap={taps}")
    for tap in SWEEP_TAPS:
        assert json.loads((root / "evaluation" / tap / "metrics.json").read_text())["tp"] >= 0
        assert json.loads((root / "model" / tap / "bundle.json").read_text())["tap"] == tap
    summary = (root / "decoders" / "summary.md").read_text()
    assert all(tap in summary for tap in SWEEP_TAPS), summary
