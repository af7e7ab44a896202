"""The paper's ablation tables from a set of finished evaluations, beside the published numbers.

Each evaluation is an `AblationEntry`: the tap it decoded (layer, step of a schedule of
`num_steps`), how its backbone was adapted, which decoder components and loss terms it switched
off, and its metrics. `ablation_tables` sorts the entries into the paper's five tables:

    layer     the DiT block, at the reference step (τ ≈ 0.7)         tab:layer-ablation
    step      the denoising step, at the reference layer (L15)        tab:timestep-ablation
    backbone  the backbone / its adaptation, at the reference tap     tab:data-ablation
    decoder   one decoder component removed, at the reference tap     tab:decoder-ablation
    loss      one loss term removed, at the reference tap             tab:loss-ablation-main

Only an entry that differs from the full configuration along a table's own axis enters it (the
layer table holds full decoders with the full loss at the reference step, and so on), so a
table compares like with like. Entries with the same coordinates (e.g. seeds) are averaged. The
"main" backbone of the layer, step, decoder and loss tables is the one most entries use (ties:
the most adapted). `layer_step_grid` is the layer × step heatmap of a metric where the entries
cover both axes. Markdown rows follow the paper's format (FAcc to 4 decimals, the rest to 2), the
best of each column in bold within each block (this run's rows; the published rows).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from vidihand.evaluation.published import (
    ABLATION_COLUMNS,
    ABLATION_DATASET,
    ABLATION_SOURCES,
    published_ablation,
)

COLUMN_TITLES = {"facc": "FAcc", "mpjpe_p": "MPJPE-p (mm)", "epe_p": "EPE-p (px)", "jitter": "Jitter (mm/frame²)"}
HIGHER_IS_BETTER = frozenset({"facc"})
DECIMALS = {"facc": 4, "mpjpe_p": 2, "epe_p": 2, "jitter": 2}

# Backbone variants, least to most adapted: the paper's row order of tab:data-ablation.
BACKBONES = (
    "Randomly initialized",
    "DINOv3",
    "Pretrained T2V",
    "Pretrained VACE",
    "Mesh overlay",
    "Joint+Mesh overlay",
)
# Decoder components (decoder.model switches) and the paper's row names.
DECODER_ROWS = {
    "ray_pe": "w/o ray-space PE",
    "heatmap_branch": "w/o Joint-Heatmap Branch",
    "fusion": "w/o Hand-Joint Fusion",
    "mixed_projection": "w/o Mixed-Projection solve",
}
# Loss changes ("geodesic": rotation_loss=mse; else a disabled term) and the paper's row names.
LOSS_ROWS = {
    "geodesic": "w/o geodesic",
    "joints3d": "w/o 3D joint L1",
    "reproj": "w/o 2D reproj",
    "acc": "w/o accel. smooth",
    "shape_con": "w/o shape cons.",
}
TITLES = {
    "layer": "Layer ablation",
    "step": "Denoising step ablation",
    "backbone": "Backbone adaptation ablation",
    "decoder": "Decoder-component ablation",
    "loss": "Loss-term ablation",
}
FIRST_COLUMN = {"layer": "Layer", "step": "Denoising step", "backbone": "Backbone / adaptation"}


@dataclass(frozen=True)
class AblationEntry:
    """One finished evaluation and the coordinates of its run along the ablation axes."""

    source: str  # where it was read from (an evaluation folder), for the JSON
    layer: int
    step: int
    num_steps: int
    backbone: str  # one of BACKBONES
    decoder_off: tuple[str, ...]  # DECODER_ROWS keys switched off
    losses_off: tuple[str, ...]  # LOSS_ROWS keys (or other term names) removed
    metrics: Mapping[str, float | None]

    @property
    def tau(self) -> float:
        return self.step / self.num_steps  # DESIGN §3: τ = step / num_steps


@dataclass
class Row:
    label: str
    metrics: dict  # column -> value (None: not computed)
    n: int = 1  # evaluations averaged
    key: object = None  # the row's coordinate along the table's axis
    sources: tuple[str, ...] = ()


def _mean(entries: Sequence[AblationEntry]) -> dict:
    out = {}
    for column in ABLATION_COLUMNS:
        values = [e.metrics.get(column) for e in entries]
        values = [float(v) for v in values if v is not None and math.isfinite(float(v))]
        out[column] = sum(values) / len(values) if values else None
    return out


def _switch_rows(rows, grouped, full_label: str, labels: dict):
    """Rows of a one-switch-off table: the full design last, the paper's rows in its order."""
    names = list(labels)
    return rows(
        grouped,
        lambda k: full_label if k is None else labels.get(k, f"w/o {k}"),
        lambda k: len(names) + 1 if k is None else (names.index(k) if k in names else len(names)),
    )


def _grouped(entries: Sequence[AblationEntry], key) -> dict:
    groups: dict = {}
    for entry in entries:
        groups.setdefault(key(entry), []).append(entry)
    return groups


def main_backbone(entries: Sequence[AblationEntry]) -> str | None:
    """The backbone most full-configuration entries use (ties: the most adapted)."""
    full = [e for e in entries if not e.decoder_off and not e.losses_off]
    if not full:
        return None
    counts = {b: sum(e.backbone == b for e in full) for b in {e.backbone for e in full}}
    order = {b: i for i, b in enumerate(BACKBONES)}
    return max(counts, key=lambda b: (counts[b], order.get(b, -1)))


def tau_label(tau: float) -> str:
    return f"τ ≈ {tau:.1f}"


def ablation_tables(entries: Sequence[AblationEntry], reference_layer: int, reference_step: int) -> dict:
    """{table: [Row, ...]} of this run's rows (tables with no entry are left out).

    Args:
        entries: The finished evaluations.
        reference_layer: The layer of the selected tap (the paper: 15), held fixed in the step,
            backbone, decoder and loss tables.
        reference_step: The step of the selected tap (the paper: 34 of 50, τ ≈ 0.7), held fixed in
            the layer, backbone, decoder and loss tables.
    """
    main = main_backbone(entries)
    full = [e for e in entries if not e.decoder_off and not e.losses_off]
    on_main = [e for e in full if e.backbone == main]
    at_ref = [e for e in entries if e.layer == reference_layer and e.step == reference_step]
    tables: dict[str, list[Row]] = {}

    def rows(groups: dict, label, order) -> list[Row]:
        return [
            Row(label(key), _mean(group), len(group), key, tuple(e.source for e in group))
            for key, group in sorted(groups.items(), key=lambda kv: order(kv[0]))
        ]

    layer = _grouped([e for e in on_main if e.step == reference_step], lambda e: e.layer)
    if layer:
        tables["layer"] = rows(layer, lambda k: f"L{k}", lambda k: k)
    step = _grouped([e for e in on_main if e.layer == reference_layer], lambda e: (e.tau, e.step))
    if step:
        tables["step"] = rows(step, lambda k: f"{tau_label(k[0])} (s{k[1]})", lambda k: k)
    backbone = _grouped([e for e in full if e in at_ref], lambda e: e.backbone)
    if backbone:
        order = {b: i for i, b in enumerate(BACKBONES)}
        tables["backbone"] = rows(backbone, str, lambda k: order.get(k, len(order)))
    # The decoder-component and loss-term tables: one switch removed at a time from the full design.
    for name, removed, kept, full_label, labels in (
        ("decoder", "decoder_off", "losses_off", "Full decoder", DECODER_ROWS),
        ("loss", "losses_off", "decoder_off", "Full design", LOSS_ROWS),
    ):
        grouped = _grouped(
            [e for e in at_ref if e.backbone == main and not getattr(e, kept) and len(getattr(e, removed)) <= 1],
            lambda e, removed=removed: getattr(e, removed)[0] if getattr(e, removed) else None,
        )
        if grouped:
            tables[name] = _switch_rows(rows, grouped, full_label, labels)
    return tables


def published_rows(table: str) -> list[Row]:
    """The paper's rows of one ablation table, labelled as this module labels ours."""
    rows = []
    for key, values in published_ablation(table).items():
        if table == "layer":
            label = f"L{key}"
        elif table == "step":
            label = tau_label(key)
        elif table == "backbone":
            label = key
        elif table == "decoder":
            label = "Full decoder" if key is None else DECODER_ROWS[key]
        else:
            label = "Full design" if key is None else LOSS_ROWS[key]
        rows.append(Row(label, dict(values), key=key))
    return rows


def best_per_column(rows: Sequence[Row]) -> dict[str, set[int]]:
    """{column: indices of the rows holding its best value} (ties all bold, as in the paper)."""
    best = {}
    for column in ABLATION_COLUMNS:
        values = [(i, r.metrics.get(column)) for i, r in enumerate(rows) if r.metrics.get(column) is not None]
        if not values:
            best[column] = set()
            continue
        pick = max if column in HIGHER_IS_BETTER else min
        target = round(pick(v for _, v in values), DECIMALS[column])
        best[column] = {i for i, v in values if round(v, DECIMALS[column]) == target}
    return best


def _cell(value: float | None, column: str, bold: bool) -> str:
    if value is None:
        return "—"
    text = f"{value:.{DECIMALS[column]}f}"
    return f"**{text}**" if bold else text


def _block(rows: Sequence[Row], source: str) -> list[str]:
    best = best_per_column(rows)
    lines = []
    for i, row in enumerate(rows):
        label = row.label + (f" (mean of {row.n})" if row.n > 1 else "")
        cells = [_cell(row.metrics.get(c), c, i in best[c]) for c in ABLATION_COLUMNS]
        lines.append("| " + " | ".join([label, source, *cells]) + " |")
    return lines


def table_markdown(name: str, rows: Sequence[Row], dataset: str, context: str) -> list[str]:
    """One table: this run's rows, then the paper's (labelled published), each block with its own bold."""
    header = [FIRST_COLUMN.get(name, "Variant"), "source", *(COLUMN_TITLES[c] for c in ABLATION_COLUMNS)]
    lines = [
        f"## {TITLES[name]}",
        "",
        context,
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
        *_block(rows, f"this run ({dataset})"),
        *_block(published_rows(name), "published (paper)"),
        "",
        f"*published (paper)* rows are the {ABLATION_SOURCES[name]} ({ABLATION_DATASET.upper()} test set), "
        "not computed by this run. **Bold**: best per column within each block; FAcc higher is better, the "
        "rest lower.",
        "",
    ]
    return lines


def layer_step_grid(entries: Sequence[AblationEntry], column: str) -> dict | None:
    """{"layers", "steps", "taus", "values"[layer][step]} of the main backbone's full-configuration
    entries, or None unless they cover at least two layers and two steps."""
    main = main_backbone(entries)
    cells = _grouped(
        [e for e in entries if e.backbone == main and not e.decoder_off and not e.losses_off],
        lambda e: (e.layer, e.step),
    )
    layers = sorted({k[0] for k in cells})
    steps = sorted({k[1] for k in cells})
    if len(layers) < 2 or len(steps) < 2:
        return None
    taus = {s: next(e.tau for (_, st), group in cells.items() if st == s for e in group) for s in steps}
    values = [[_mean(cells[(layer, s)])[column] if (layer, s) in cells else None for s in steps] for layer in layers]
    return {"column": column, "layers": layers, "steps": steps, "taus": [taus[s] for s in steps], "values": values}


def plot_heatmaps(grids: Sequence[dict], path) -> None:
    """One PNG: a panel per grid (layer rows × step columns), every cell annotated."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, len(grids), figsize=(4.5 * len(grids), 3.6), squeeze=False)
    for ax, grid in zip(axes[0], grids):
        column = grid["column"]
        data = np.array([[np.nan if v is None else v for v in row] for row in grid["values"]], dtype=float)
        # Brighter is better in both panels: FAcc is higher-better, MPJPE-p lower-better.
        cmap = "viridis" if column in HIGHER_IS_BETTER else "viridis_r"
        image = ax.imshow(data, cmap=cmap, aspect="auto")
        ax.set_xticks(range(len(grid["steps"])), [f"s{s}\nτ={t:.2f}" for s, t in zip(grid["steps"], grid["taus"])])
        ax.set_yticks(range(len(grid["layers"])), [f"L{layer}" for layer in grid["layers"]])
        ax.set_xlabel("denoising step")
        ax.set_ylabel("DiT layer")
        ax.set_title(COLUMN_TITLES[column])
        for i in range(data.shape[0]):
            for j in range(data.shape[1]):
                if np.isfinite(data[i, j]):
                    ax.text(j, i, f"{data[i, j]:.{DECIMALS[column]}f}", ha="center", va="center", fontsize=8, color="w")
        fig.colorbar(image, ax=ax, shrink=0.8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_tables(tables: Mapping[str, Sequence[Row]], path) -> None:
    """One PNG: per table a row of panels (one per column), this run's bars beside the published ones."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(tables)
    fig, axes = plt.subplots(len(names), len(ABLATION_COLUMNS), figsize=(16, 2.8 * len(names)), squeeze=False)
    for r, name in enumerate(names):
        ours, paper = list(tables[name]), published_rows(name)
        for c, column in enumerate(ABLATION_COLUMNS):
            ax = axes[r][c]
            labels = [row.label for row in ours] + [f"{row.label} (paper)" for row in paper]
            values = [row.metrics.get(column) for row in ours + paper]
            colours = ["#d62728"] * len(ours) + ["#9ecae1"] * len(paper)
            ax.barh(range(len(values)), [0 if v is None else v for v in values], color=colours)
            ax.set_yticks(range(len(values)), labels, fontsize=7)
            ax.invert_yaxis()
            ax.set_title(f"{TITLES[name]}: {COLUMN_TITLES[column]}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def row_to_json(row: Row) -> dict:
    return {"label": row.label, "key": row.key, "n": row.n, "metrics": row.metrics, "sources": list(row.sources)}
