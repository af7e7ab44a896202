"""`decoders/summary.md`: one row per decoder trained in a run tree, with its test metrics once
evaluated. Written by `train_decoder` after each run and by a sweep once all its jobs ended."""

from __future__ import annotations

import json
from pathlib import Path

from cache_schema import artifact as art
from cache_schema.layout import METRICS_FILE, RESULT_FILE, SWEEP_SUMMARY, RunLayout


def write_sweep_summary(layout: RunLayout) -> Path:
    """`decoders/summary.md`: one row per trained tap (and its test metrics when evaluated)."""
    rows = []
    for result_path in sorted(layout.decoders.glob(f"*/{RESULT_FILE}")):
        body = json.loads(result_path.read_text())
        metrics_path = layout.evaluation(body["tap"]) / METRICS_FILE
        metrics = json.loads(metrics_path.read_text()) if metrics_path.exists() else {}
        rows.append((body, metrics))
    lines = [
        "# Decoder sweep",
        "",
        "| tap | steps | final loss | F1 | MPJPE-p (mm) | PA-MPJPE-p (mm) | EPE-p (px) |",
        "|---|---|---|---|---|---|---|",
    ]

    def fmt(v, spec=".4g"):
        return "—" if v is None else format(v, spec)

    for body, m in rows:
        lines.append(
            f"| {body['tap']} | {body['steps']} | {fmt(body['final_losses'].get('loss/total'))} | "
            f"{fmt(m.get('f1'))} | {fmt(m.get('mpjpe_p'))} | {fmt(m.get('pa_mpjpe_p'))} | {fmt(m.get('epe_p'))} |"
        )
    path = layout.decoders / SWEEP_SUMMARY
    art.atomic_write_text(path, "\n".join(lines) + "\n")
    return path
