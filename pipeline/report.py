"""`python -m pipeline report`: the paper's ablation tables from the evaluations of one or more run trees.

Every `evaluation/{tap}/metrics.json` of every run tree in `report.roots` (default: `paths.root`)
is one entry. What its run varied is read back from the artifacts that made it, never from the
command line that ran it, so a table can combine sweeps, single runs and run trees made months
apart:

- the tap (layer, step) from the folder name, the schedule's length from the feature cache's
  provenance (`sampler.num_steps`), so τ = step / num_steps;
- the backbone variant from the feature cache's provenance and the run tree's fine-tune phases:
  `random_init` → "Randomly initialized", `extraction: noised_latents` → "Pretrained T2V", no VACE
  checkpoint → "Pretrained VACE", fine-tuned with a `joint` phase → "Joint+Mesh overlay", with the
  mesh phase only → "Mesh overlay";
- the decoder components and loss terms switched off from the decoder's provenance (its switches
  at their defaults are left out of it, vidihand/decoder/switches.py: present means changed).

The tables themselves are vidihand/evaluation/ablation_tables.py's.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from cache_schema import artifact as art
from cache_schema.layout import METRICS_FILE, RESULT_FILE, RunLayout
from cache_schema.storage import location
from pipeline.errors import PipelineError

OUTPUT_DIR = "ablation"  # under paths.root unless report.output names a folder
MARKDOWN = "ablation.md"
JSON = "ablation.json"
HEATMAP_PNG = "ablation_heatmap.png"
TABLES_PNG = "ablation_tables.png"

_TAP = re.compile(r"^L(\d+)_s(\d+)$")


def backbone_variant(layout: RunLayout, features_inputs: dict) -> str:
    """The row of tab:data-ablation this run tree's features belong to."""
    if features_inputs.get("random_init"):
        return "Randomly initialized"
    if features_inputs.get("extraction") == "noised_latents":
        return "Pretrained T2V"
    if not (features_inputs.get("backbone") or {}).get("vace_checkpoint_sha256"):
        return "Pretrained VACE"
    phases = {p.parent.name for p in layout.finetune.glob(f"*/{RESULT_FILE}")} if layout.finetune.exists() else set()
    return "Joint+Mesh overlay" if "joint" in phases else "Mesh overlay"


def _switched_off(decoder_inputs: dict) -> tuple[tuple[str, ...], tuple[str, ...]]:
    from vidihand.decoder.switches import LOSS_SWITCHES, MODEL_SWITCHES

    model = decoder_inputs.get("decoder") or {}
    decoder_off = []
    for key in MODEL_SWITCHES:
        if key in model:  # present in the provenance only when not at its default
            decoder_off.append(key if model[key] is False else f"{key}={model[key]}")
    losses = (decoder_inputs.get("train") or {}).get("losses") or {}
    losses_off = []
    if "rotation_loss" in losses and "rotation_loss" in LOSS_SWITCHES:
        losses_off.append(
            "geodesic" if losses["rotation_loss"] == "mse" else f"rotation_loss={losses['rotation_loss']}"
        )
    losses_off += [str(t) for t in losses.get("disable") or []]
    return tuple(decoder_off), tuple(losses_off)


def collect_entries(roots: list[Path]) -> tuple[list, list[str]]:
    """(AblationEntry per finished evaluation, notes on what was found but left out)."""
    from vidihand.evaluation.ablation_tables import AblationEntry

    entries, notes = [], []
    for root in roots:
        layout = RunLayout.at(root)  # a sweep's tree may read its upstream in another (upstream.json)
        if not layout.root.exists():
            raise PipelineError(f"report.roots: {layout.root} does not exist; name run trees (paths.root of a run)")
        fmeta = art.read_meta(layout.features)
        evaluations = sorted(layout.root.glob(f"evaluation/*/{METRICS_FILE}"))
        if fmeta is None:
            notes.append(f"{layout.root}: no feature cache, so no tap to place; skipped")
            continue
        num_steps = int((fmeta.provenance_inputs.get("sampler") or {}).get("num_steps", 0))
        variant = backbone_variant(layout, fmeta.provenance_inputs)
        for metrics_path in evaluations:
            tap = metrics_path.parent.name
            match = _TAP.match(tap)
            dmeta = art.read_meta(layout.decoder(tap))
            if match is None or dmeta is None or num_steps <= 0:
                notes.append(f"{metrics_path}: no decoder artifact for tap {tap!r} beside it; skipped")
                continue
            try:
                metrics = json.loads(metrics_path.read_text())
            except (OSError, ValueError) as exc:
                raise PipelineError(
                    f"{metrics_path}: unreadable ({exc}); rerun its evaluation: python -m pipeline run "
                    f"stage=evaluate paths.root={layout.root} decoder.tap={tap} force=true"
                ) from None
            decoder_off, losses_off = _switched_off(dmeta.provenance_inputs)
            entries.append(
                AblationEntry(
                    source=str(metrics_path.parent),
                    layer=int(match.group(1)),
                    step=int(match.group(2)),
                    num_steps=num_steps,
                    backbone=variant,
                    decoder_off=decoder_off,
                    losses_off=losses_off,
                    metrics={k: metrics.get(k) for k in ("facc", "mpjpe_p", "epe_p", "jitter")},
                )
            )
    return entries, notes


def _reference_tap(cfg: dict) -> tuple[int, int, str]:
    s = cfg.get("report") or {}
    tap = s.get("reference_tap") or ((cfg.get("backbone") or {}).get("default_taps") or [None])[0]
    match = _TAP.match(str(tap))
    if match is None:
        raise PipelineError(f"report.reference_tap={tap!r} is not a tap name like L15_s34 (layer, step)")
    return int(match.group(1)), int(match.group(2)), str(tap)


def write_ablation_report(cfg: dict) -> int:
    """Collect, tabulate and write ablation.md / .json / .png; returns the exit code."""
    from vidihand.evaluation import ablation_tables as tables

    s = cfg.get("report") or {}
    roots = [location(r) for r in (s.get("roots") or [cfg["paths"]["root"]])]
    layer, step, tap = _reference_tap(cfg)
    entries, notes = collect_entries(roots)
    if not entries:
        raise PipelineError(
            f"no finished evaluation under {', '.join(map(str, roots))} (evaluation/<tap>/{METRICS_FILE}); "
            "run the sweep first (docs/sweeps.md)"
        )
    found = tables.ablation_tables(entries, layer, step)
    dataset = str((cfg.get("dataset") or {}).get("name", ""))
    out = Path(s.get("output") or Path(cfg["paths"]["root"]) / OUTPUT_DIR)
    out.mkdir(parents=True, exist_ok=True)
    main = tables.main_backbone(entries)
    contexts = {
        "layer": f"DiT layer at the reference step s{step}, backbone {main}.",
        "step": f"Denoising step at the reference layer L{layer}, backbone {main}.",
        "backbone": f"Backbone / adaptation at the reference tap {tap}, full decoder and loss.",
        "decoder": f"One decoder component removed at {tap}, backbone {main}.",
        "loss": f"One loss term removed at {tap}, backbone {main}.",
    }
    taus = {e.tau for e in entries if e.step == step}
    if taus:
        contexts["layer"] = (
            f"DiT layer at the reference step s{step} (τ = {', '.join(f'{t:.2f}' for t in sorted(taus))}), "
            f"backbone {main}."
        )
    lines = [
        "# Ablation tables",
        "",
        f"{len(entries)} evaluation(s) from {', '.join(map(str, roots))}; reference tap {tap}. Paper tables "
        "with no matching evaluation are left out; docs/sweeps.md lists the runs that fill each.",
        "",
    ]
    for name, rows in found.items():
        lines += tables.table_markdown(name, rows, dataset, contexts[name])
    grids = [g for g in (tables.layer_step_grid(entries, c) for c in ("mpjpe_p", "facc")) if g is not None]
    if grids:
        tables.plot_heatmaps(grids, out / HEATMAP_PNG)
        lines += ["## Layer × step", "", f"![layer × step heatmap of MPJPE-p and FAcc]({HEATMAP_PNG})", ""]
    if found:
        tables.plot_tables(found, out / TABLES_PNG)
        lines += [f"![the tables as bars, this run beside the paper]({TABLES_PNG})", ""]
    if notes:
        lines += ["## Left out", "", *(f"- {n}" for n in notes), ""]
    from vidihand.evaluation.published import ABLATION_SOURCES

    body = {
        "reference_tap": tap,
        "roots": [str(r) for r in roots],
        "main_backbone": main,
        "tables": {
            name: {
                "title": tables.TITLES[name],
                "rows": [tables.row_to_json(r) for r in rows],
                "best": {c: sorted(i) for c, i in tables.best_per_column(rows).items()},
                "published": {
                    "source": ABLATION_SOURCES[name],
                    "rows": [tables.row_to_json(r) for r in tables.published_rows(name)],
                },
            }
            for name, rows in found.items()
        },
        "heatmaps": grids,
        "entries": [
            {
                "source": e.source,
                "layer": e.layer,
                "step": e.step,
                "num_steps": e.num_steps,
                "backbone": e.backbone,
                "decoder_off": list(e.decoder_off),
                "losses_off": list(e.losses_off),
                "metrics": dict(e.metrics),
            }
            for e in entries
        ],
        "left_out": notes,
    }
    art.atomic_write_text(out / JSON, json.dumps(body, indent=1, default=str))
    art.atomic_write_text(out / MARKDOWN, "\n".join(lines))
    print(f"report: {len(found)} table(s) from {len(entries)} evaluation(s) -> {out / MARKDOWN}")
    for line in notes:
        print(f"report: left out: {line}")
    return 0
