"""Human-readable evaluation report: report.md plus PNG plots (the report docs/evaluation.md asks for).

The Markdown table follows the paper's column order. For the paper's datasets (ARCTIC, HOT3D,
HOI4D) the paper's published rows are listed beside ours and labelled as published figures, so
nobody mistakes them for numbers this run computed. Plots use matplotlib's Agg canvas directly
(no pyplot, no global backend switch), so importing this module changes nothing for a notebook.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from vidihand.conventions import SIDES
from vidihand.evaluation.metrics import NOT_AVAILABLE, EvaluationDetails
from vidihand.evaluation.published import (
    COLUMN_TITLES,
    COLUMNS,
    HIGHER_IS_BETTER,
    SOURCE,
    published_per_side_f1,
    published_rows,
)

FLOOR_NAME = "all-miss floor"  # predicting nothing: every hand a miss charged the placeholder
PLOT_FILES = {
    "bars": "metrics_bars.png",
    "visibility": "error_vs_visible_joints.png",
    "timeline": "detection_timeline.png",
}
# Per (frame, side) detection state drawn by the timeline, in colour-map order.
TIMELINE_STATES = ("no hand", "TP", "FN", "FP", "TP + FP", "FN + FP")
_TIMELINE_COLOURS = ("#f0f0f0", "#2ca02c", "#d62728", "#ff7f0e", "#bcbd22", "#8c1a1a")


def _fmt(value) -> str:
    return "—" if value is None else ("n/a" if not np.isfinite(value) else f"{value:.3f}")


def metric_cell(metrics: Mapping, column: str) -> str:
    """One metric of a method's row: its value, "—" for an empty denominator, or the words saying the
    method cannot be scored on it (a joints-only method's GO-p: `metrics.NEEDS_BEYOND_JOINTS`)."""
    return NOT_AVAILABLE if column in (metrics.get("unavailable") or {}) else _fmt(metrics.get(column))


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def metrics_table(metrics: Mapping, method_name: str, dataset_name: str, floor: Mapping | None = None) -> list[str]:
    """Markdown lines: our row, the all-miss floor (when given), then the paper's published rows for
    this dataset (if any)."""
    lines = [_row(["Method", "Source"] + [COLUMN_TITLES[c] for c in COLUMNS]), _row(["---"] * (len(COLUMNS) + 2))]
    lines.append(_row([f"**{method_name}**", "this run"] + [metric_cell(metrics, c) for c in COLUMNS]))
    if floor is not None:
        lines.append(_row([FLOOR_NAME, "this run (no prediction)"] + [_fmt(floor.get(c)) for c in COLUMNS]))
    for method, values in published_rows(dataset_name).items():
        lines.append(_row([method, "published (paper)"] + [_fmt(values[c]) for c in COLUMNS]))
    return lines


def per_side_table(metrics: Mapping, method_name: str, dataset_name: str) -> list[str]:
    lines = [_row(["Method", "Source", "Side", "Recall", "Precision", "F1", "TP", "FN", "FP"]), _row(["---"] * 9)]
    for side in SIDES:
        s = metrics["per_side"][side]
        lines.append(
            _row(
                [
                    f"**{method_name}**",
                    "this run",
                    side,
                    _fmt(s["recall"]),
                    _fmt(s["precision"]),
                    _fmt(s["f1"]),
                    str(s["tp"]),
                    str(s["fn"]),
                    str(s["fp"]),
                ]
            )
        )
    lines.append(
        _row(
            [
                f"**{method_name}**",
                "this run",
                "total",
                _fmt(metrics["recall"]),
                _fmt(metrics["precision"]),
                _fmt(metrics["f1"]),
                str(metrics["tp"]),
                str(metrics["fn"]),
                str(metrics["fp"]),
            ]
        )
    )
    published = published_per_side_f1(dataset_name)
    if published:
        lines += [
            "",
            "Published per-side F1 (paper, supplementary Tab. detection-summary):",
            "",
            _row(["Method", "F1 left", "F1 right", "F1 total"]),
            _row(["---"] * 4),
        ]
        for method, f1 in published.items():
            lines.append(_row([method, _fmt(f1["left"]), _fmt(f1["right"]), _fmt(f1["total"])]))
    return lines


def joints_only_note(metrics: Mapping, method_name: str) -> list[str]:
    """A paragraph for a method scored without mesh or rotations (else nothing)."""
    lines = []
    if metrics.get("matching_box") == "joints":
        lines.append(
            f"{method_name} gives no mesh vertices: it is matched by the box of its 21 projected joints "
            "(docs/scoring.md, joints-only methods)."
        )
    for name, needs in (metrics.get("unavailable") or {}).items():
        lines.append(f"{COLUMN_TITLES.get(name, name)}: {NOT_AVAILABLE} (it needs {needs}).")
    return [" ".join(lines), ""] if lines else []


def world_section(metrics: Mapping, method_name: str, heading: str = "##") -> list[str]:
    """Markdown of the world-frame metrics (`metrics["world"]`, vidihand/evaluation/world.py): W-MPJPE
    and WA-MPJPE pooled and per side, or the line saying why there are none; nothing when not computed."""
    world = metrics.get("world")
    if not world:
        return []
    lines = [f"{heading} World frame", ""]
    if world.get("reason"):
        return lines + [f"W-MPJPE and WA-MPJPE: not computed — {world['reason']}.", ""]
    left = world["left_out"]
    lines += [
        "True positives moved into the world by their frame's camera pose; one similarity (rotation, translation, "
        "scale) per window of one segment and one side, fitted on its first two matched frames (W-MPJPE) or on all "
        f"of them (WA-MPJPE); mm over {world['hands']} matched hand(s) in {world['windows']} window(s) "
        f"({left['no_pose']} TP(s) without a camera pose and {left['short_window']} in windows of fewer than two "
        "matched frames left out). Not coverage-aware: misses are not charged, read them beside F1.",
        "",
        _row(["Method", "Side", "W-MPJPE", "WA-MPJPE", "Hands"]),
        _row(["---"] * 5),
        _row([f"**{method_name}**", "both", _fmt(world["w_mpjpe"]), _fmt(world["wa_mpjpe"]), str(world["hands"])]),
    ]
    for side in SIDES:
        s = world["per_side"][side]
        lines.append(_row([f"**{method_name}**", side, _fmt(s["w_mpjpe"]), _fmt(s["wa_mpjpe"]), str(s["hands"])]))
    if world.get("datasets_without_poses"):
        lines += ["", f"Without camera poses (not in these numbers): {', '.join(world['datasets_without_poses'])}."]
    return lines + [""]


def write_report(
    out_dir,
    metrics: Mapping,
    details: EvaluationDetails,
    dataset_name: str,
    method_name: str,
    timeline_segments: int = 4,
    floor: Mapping | None = None,
    per_dataset: Mapping[str, Mapping] | None = None,
    looked: Mapping | None = None,
) -> Path:
    """Write OUT/report.md and the PNG plots it links; return the report's path.

    floor: the all-miss metrics (predicting nothing), shown beside ours in the table and the plot.
    per_dataset: {dataset: {"metrics", "floor"}} of a run over several datasets: one section each,
    with that dataset's published rows, after the pooled block.
    looked: the qualitative panels and the recording (`looking_section`), listed after the plots.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plot_metric_bars(out / PLOT_FILES["bars"], metrics, method_name, dataset_name, floor)
    plot_error_vs_visibility(out / PLOT_FILES["visibility"], details, method_name)
    plot_detection_timeline(out / PLOT_FILES["timeline"], details, timeline_segments)
    has_published = bool(published_rows(dataset_name))
    lines = [
        f"# Evaluation of {method_name} on {dataset_name}",
        "",
        "Coverage-aware protocol (docs/evaluation.md): every on-screen ground-truth hand is scored; a missed one "
        "is charged the canonical-hand placeholder. Detection is higher-better, the rest lower-better.",
        "",
        f"Counts: {metrics['tp']} TP, {metrics['fn']} FN, {metrics['fp']} FP over {metrics['frames']} frames "
        "with an on-screen ground-truth hand.",
        "",
        *joints_only_note(metrics, method_name),
        "## Main metrics" + (" (pooled over every dataset)" if per_dataset else ""),
        "",
        *metrics_table(metrics, method_name, dataset_name, floor),
        "",
    ]
    if has_published:
        lines += [
            f"Rows marked *published (paper)* are figures copied from the {SOURCE} for {dataset_name}, "
            "computed by the paper's authors on their data — not by this run.",
            "",
        ]
    lines += [
        "## Per-side detection",
        "",
        *per_side_table(metrics, method_name, dataset_name),
        "",
        *world_section(metrics, method_name),
        "## Plots",
        "",
        f"![metrics{' against the published rows' if has_published else ''}]({PLOT_FILES['bars']})",
        "",
        f"![error versus fraction of visible ground-truth joints]({PLOT_FILES['visibility']})",
        "",
        f"![per-frame detection timeline]({PLOT_FILES['timeline']})",
        "",
    ]
    lines += looking_section(out, looked or {})
    for name, block in (per_dataset or {}).items():
        lines += dataset_section(out, name, block, method_name)
    path = out / "report.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def looking_section(out: Path, looked: Mapping) -> list[str]:
    """Markdown listing the qualitative panels (contact sheet, one row per frame with why it was
    chosen) and the 3D recording (how to open it), when this evaluation made them.

    looked: {"panels": [{"segment_id", "frame", "reason", "file"}], "sheet": path, "rule": text,
    "recording": {"file", "frames", "bytes", "rerun_version"}} (any part may be absent).
    """
    from vidihand.evaluation.qualitative import VIEWPOINTS

    def rel(path) -> str:
        return Path(path).relative_to(out).as_posix()

    lines = []
    if looked.get("panels"):
        views = "; ".join(f"View {v.name}: {v.label}" for v in VIEWPOINTS)
        lines += [
            "## Qualitative panels",
            "",
            "One panel per frame: a column per method (ground truth, ours, every compared method), five rows — "
            f"the projected 2D joints, the mesh overlay and three novel viewpoints about the hands ({views}; "
            "floor grid, the camera and its line of sight drawn in). Left hands blue, right red, as in overlay.mp4; "
            "a missed hand is left out, its slot outlined where the ground truth projects.",
            "",
            f"Frames: {looked.get('rule', '')}.",
            "",
        ]
        if looked.get("sheet"):
            lines += [f"![contact sheet of the panels]({rel(looked['sheet'])})", ""]
        lines += [_row(["#", "Segment", "Frame", "Why", "Panel"]), _row(["---"] * 5)]
        for k, e in enumerate(looked["panels"]):
            file = rel(e["file"])
            lines.append(
                _row([str(k + 1), e["segment_id"], str(e["frame"]), e["reason"], f"[{Path(file).name}]({file})"])
            )
        lines.append("")
    rec = looked.get("recording")
    if rec:
        lines += [
            "## 3D recording",
            "",
            f"[{rel(rec['file'])}]({rel(rec['file'])}): {rec['frames']} frames, {rec['bytes'] / 1e6:.1f} MB, "
            f"written with rerun-sdk {rec['rerun_version']}. Open it with `rerun {rel(rec['file'])}` (the viewer of "
            "the same rerun-sdk release: `pip install 'vidihand[viewer]'`).",
            "",
        ]
    return lines


def dataset_section(out: Path, name: str, block: Mapping, method_name: str) -> list[str]:
    """Markdown of one dataset of a multi-dataset run (and its bar plot): metrics beside the all-miss
    floor and the paper's rows for that dataset, per-side detection."""
    m, floor = block["metrics"], block.get("floor")
    plot = f"metrics_bars_{name}.png"
    plot_metric_bars(out / plot, m, method_name, name, floor)
    lines = [
        f"## Dataset: {name}",
        "",
        f"Counts: {m['tp']} TP, {m['fn']} FN, {m['fp']} FP over {m['frames']} frames with an on-screen "
        "ground-truth hand.",
        "",
        *metrics_table(m, method_name, name, floor),
        "",
    ]
    if published_rows(name):
        lines += [f"Rows marked *published (paper)* are the {SOURCE} figures for {name}, not this run's.", ""]
    lines += [*per_side_table(m, method_name, name), "", *world_section(m, method_name, "###")]
    lines += [f"![{name} metrics]({plot})", ""]
    return lines


def _pair_cell(a, b) -> str:
    """`a / b` with the lower (better) value in bold, as in the paper's co-predicted tables."""
    if a is None or b is None:
        return f"{_fmt(a)} / {_fmt(b)}"
    fa, fb = _fmt(a), _fmt(b)
    return f"**{fa}** / {fb}" if a < b else (f"{fa} / **{fb}**" if b < a else f"{fa} / {fb}")


def write_comparison_report(out_dir, comparison: Mapping, dataset_name: str) -> Path:
    """OUT/comparison.md from `vidihand.evaluation.comparison.compare_methods`: the nine metrics of
    every method, per-side detection F1, and the pairwise co-predicted table (cells "A / B", lower in bold)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lines = [
        f"# Comparison of {len(comparison['metrics'])} methods on {dataset_name}",
        "",
        "## Main metrics",
        "",
        _row(["Method", "Source"] + [COLUMN_TITLES[c] for c in COLUMNS]),
        _row(["---"] * (len(COLUMNS) + 2)),
    ]
    for method, m in comparison["metrics"].items():
        lines.append(_row([f"**{method}**", "this run"] + [metric_cell(m, c) for c in COLUMNS]))
    for method, values in published_rows(dataset_name).items():
        lines.append(_row([method, "published (paper)"] + [_fmt(values[c]) for c in COLUMNS]))
    if published_rows(dataset_name):
        lines += ["", f"*published (paper)* rows are the {SOURCE}, not computed by this run."]
    lines += ["", "## Per-side detection F1", "", _row(["Method", "L", "R", "Tot"]), _row(["---"] * 4)]
    for method, f1 in comparison["per_side_f1"].items():
        lines.append(_row([method, _fmt(f1["left"]), _fmt(f1["right"]), _fmt(f1["total"])]))
    lines += [
        "",
        "## Pairwise comparison on co-predicted hands",
        "",
        "Each cell is A / B on the (segment, frame, side) samples where both methods emit a kept "
        "same-side prediction and the ground-truth hand is on screen (identity pairing, no IoU gate).",
        "",
        _row(["A", "B", "Samples", "MPJPE (mm)", "PA-MPJPE (mm)", "EPE2D (px)", "GO (°)", "CT (m)"]),
        _row(["---"] * 8),
    ]
    for pair in comparison["co_predicted"]:
        a, b = pair["a_metrics"], pair["b_metrics"]
        lines.append(
            _row(
                [pair["a"], pair["b"], str(pair["samples"])]
                + [_pair_cell(a[k], b[k]) for k in ("mpjpe", "pa_mpjpe", "epe", "go", "ct")]
            )
        )
    path = out / "comparison.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


# --------------------------------------------------------------------------- plots


def _save(fig: Figure, path: Path, rect=(0, 0, 1, 1)) -> None:
    FigureCanvasAgg(fig)
    fig.tight_layout(rect=rect)
    fig.savefig(path, dpi=100)


def plot_metric_bars(path, metrics: Mapping, method_name: str, dataset_name: str, floor: Mapping | None = None) -> None:
    """One panel per metric: our value (highlighted) beside the all-miss floor (grey; what predicting
    nothing scores) and each published row of the dataset (blue), so every panel compares."""
    published = published_rows(dataset_name)
    floors = [FLOOR_NAME] if floor is not None else []
    names = list(published) + floors + [f"{method_name} (this run)"]
    fig = Figure(figsize=(15, 10))
    for k, column in enumerate(COLUMNS):
        ax = fig.add_subplot(3, 3, k + 1)
        values = [published[m][column] for m in published] + [floor.get(column) for _ in floors] + [metrics.get(column)]
        heights = [np.nan if v is None else v for v in values]
        colours = ["#9ecae1"] * len(published) + ["#bdbdbd"] * len(floors) + ["#d62728"]
        ax.barh(np.arange(len(names)), heights, color=colours)
        ax.set_yticks(np.arange(len(names)), names, fontsize=7)
        better = "higher" if column in HIGHER_IS_BETTER else "lower"
        ax.set_title(f"{COLUMN_TITLES[column]} ({better} is better)", fontsize=9)
        if column in (metrics.get("unavailable") or {}):
            ax.text(0.5, 0.02, f"this run: {NOT_AVAILABLE}", transform=ax.transAxes, ha="center", fontsize=7)
        elif metrics.get(column) is None:
            ax.text(0.5, 0.02, "this run: n/a (empty denominator)", transform=ax.transAxes, ha="center", fontsize=7)
    against = [
        t for t, on in (("the all-miss floor (grey)", floors), ("published paper figures (blue)", published)) if on
    ]
    if against:
        fig.suptitle(f"{dataset_name}: this run (red) vs {' and '.join(against)}", fontsize=11)
    _save(fig, Path(path), rect=(0, 0, 1, 0.96))


def plot_error_vs_visibility(path, details: EvaluationDetails, method_name: str) -> None:
    """Per-sample MPJPE and EPE of TPs against the fraction of on-screen GT joints, with bin means."""
    s = details.samples.to_pydict()
    status = np.asarray(s["status"], dtype=object)
    vis = np.asarray(s["visible_fraction"], dtype=np.float64)
    fig = Figure(figsize=(11, 4.5))
    for k, (column, unit) in enumerate((("mpjpe", "mm"), ("epe", "px"))):
        ax = fig.add_subplot(1, 2, k + 1)
        err = np.asarray(s[column], dtype=np.float64)
        tp = status == "tp"
        ax.scatter(vis[tp], err[tp], s=4, alpha=0.3, color="#1f77b4", label="TP samples")
        bins = np.linspace(0, 1, 11)
        which = np.clip(np.digitize(vis[tp], bins) - 1, 0, 9)
        means = [err[tp][which == b].mean() if (which == b).any() else np.nan for b in range(10)]
        ax.plot((bins[:-1] + bins[1:]) / 2, means, "o-", color="#d62728", label="TP bin mean")
        ax.set_xlabel("fraction of ground-truth joints on screen")
        ax.set_ylabel(f"{column.upper()} ({unit})")
        ax.set_xlim(0, 1.02)
        ax.set_title(
            f"{method_name}: {column.upper()} vs visibility ({int(tp.sum())} TP, {int((~tp).sum())} FN)", fontsize=9
        )
        ax.legend(fontsize=7)
    _save(fig, Path(path))


def timeline_states(details: EvaluationDetails) -> dict[str, np.ndarray]:
    """{segment_id: [2, num_frames] int} of TIMELINE_STATES indices (row 0 left, row 1 right)."""
    f = details.frames.to_pydict()
    tp, fn, fp = (np.asarray(f[k]) for k in ("tp", "fn", "fp"))
    state = np.zeros(len(tp), np.int64)
    state[(fp > 0) & (tp == 0) & (fn == 0)] = 3
    state[tp > 0] = np.where(fp[tp > 0] > 0, 4, 1)
    state[fn > 0] = np.where(fp[fn > 0] > 0, 5, 2)
    seg = np.asarray(f["segment_id"], dtype=object)
    frame, side = np.asarray(f["frame"]), (np.asarray(f["side"], dtype=object) == "right").astype(int)
    out = {}
    for s in dict.fromkeys(seg):  # keeps the cameras' order
        m = seg == s
        grid = np.zeros((2, frame[m].max() + 1), np.int64)
        grid[side[m], frame[m]] = state[m]
        out[s] = grid
    return out


def plot_detection_timeline(path, details: EvaluationDetails, segments: int = 4) -> None:
    """Per-frame TP/FN/FP strips (left and right) of the `segments` segments with the most errors."""
    grids = timeline_states(details)
    errors = {s: int(np.isin(g, (2, 3, 4, 5)).sum()) for s, g in grids.items()}
    chosen = sorted(grids, key=lambda s: -errors[s])[: max(1, segments)] if grids else []
    fig = Figure(figsize=(12, 1.2 + 1.1 * max(1, len(chosen))))
    cmap = ListedColormap(_TIMELINE_COLOURS)
    for k, s in enumerate(chosen):
        ax = fig.add_subplot(len(chosen), 1, k + 1)
        ax.imshow(
            grids[s], aspect="auto", cmap=cmap, vmin=-0.5, vmax=len(TIMELINE_STATES) - 0.5, interpolation="nearest"
        )
        ax.set_yticks([0, 1], list(SIDES), fontsize=7)  # row 0 left, row 1 right
        ax.set_title(f"{s} ({errors[s]} frame-sides with an error)", fontsize=8)
        if k == len(chosen) - 1:
            ax.set_xlabel("frame")
    handles = [Patch(color=c, label=n) for c, n in zip(_TIMELINE_COLOURS, TIMELINE_STATES)]
    fig.legend(handles=handles, loc="lower center", ncol=len(TIMELINE_STATES), fontsize=7)
    _save(fig, Path(path), rect=(0, 0.1, 1, 1))
