"""The upstream work a sweep's jobs share (every stage before the decoder: segments ... features),
built once per run tree before any job starts, with every tap of its jobs; run trees whose upstream
config is the same share one upstream by links."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

from cache_schema.layout import RunLayout
from pipeline.runtime import ClusterInfo
from pipeline.sweep.launch import job_command, start_process, tail
from pipeline.sweep.plan import SweepJob, override_key, sweep_taps, upstream_view


def upstream_folders(cfg: dict) -> list[Path]:
    """The shared artifacts of a run tree: every folder a stage before the decoder writes."""
    layout = RunLayout.of(cfg)
    folders = [layout.segments, layout.targets, layout.latents, layout.finetune, layout.features]
    hand_model = Path(str((cfg.get("hand_model") or {}).get("path", "")))
    if hand_model.is_relative_to(layout.root):  # the synthetic MANO pair, made inside the run tree
        folders.append(hand_model)
    return folders


def _under_root(value: Any, root: str) -> Any:
    """`value` with paths inside the run tree written relative to it (`hand_model.path` of the
    synthetic pair is `{paths.root}/hand_model`: the same setting in every tree)."""
    if isinstance(value, dict):
        return {k: _under_root(v, root) for k, v in value.items()}
    if isinstance(value, list):
        return [_under_root(v, root) for v in value]
    if isinstance(value, str) and (value == root or value.startswith(root + os.sep)):
        return "{paths.root}" + value[len(root) :]
    return value


def share_upstream(todo: list[SweepJob]) -> dict[Path, Path]:
    """{run tree: the run tree whose upstream it uses}: jobs in run trees of their own (an ablation
    each, `paths.root='runs/x_${decoder.model.fusion}'`) whose upstream config is the same share one
    upstream: the first tree builds it, the others link its folders (symbolic links; provenance holds
    no paths). A tree that already holds an upstream folder of its own keeps all of its own."""
    by_upstream: dict[str, Path] = {}
    shared: dict[Path, Path] = {}
    for job in todo:
        if job.root in shared or job.stage != "all":
            continue
        view = _under_root({k: v for k, v in upstream_view(job.cfg).items() if k != "paths"}, str(job.root))
        owner = by_upstream.setdefault(json.dumps(view, sort_keys=True, default=str), job.root)
        shared[job.root] = owner
        if owner == job.root:
            continue
        mine = upstream_folders(job.cfg)
        theirs = [owner / f.relative_to(job.root) for f in mine]
        if any(f.exists() or f.is_symlink() for f in mine):
            shared[job.root] = job.root  # its own upstream (complete or not): built in place
            continue
        job.root.mkdir(parents=True, exist_ok=True)
        for link, target in zip(mine, theirs):
            link.parent.mkdir(parents=True, exist_ok=True)
            link.symlink_to(target, target_is_directory=True)
        print(f"sweep: {job.root} uses the upstream of {owner} (linked: {', '.join(f.name for f in mine)})")
    return shared


def run_upstream(todo: list[SweepJob], sweep_dir: Path, cluster: ClusterInfo) -> int:
    """Per run tree, once: every stage before the decoder, with every tap of the tree's jobs (and of
    the jobs of the trees that share its upstream)."""
    from pipeline.dag import stage_states
    from pipeline.stage import dag_order

    shared = share_upstream(todo)
    taps = sweep_taps(todo)
    for root, owner in shared.items():
        if owner != root:
            taps[owner] = list(dict.fromkeys([*taps[owner], *taps[root]]))
    code = 0
    for i, root in enumerate(dict.fromkeys(j.root for j in todo)):
        first = next(j for j in todo if j.root == root)
        if first.stage != "all" or shared.get(root, root) != root:
            continue  # one stage per job: its upstream must be complete (the job says so if not)
        tap_list = f"extract.taps=[{','.join(taps[root])}]"
        upstream_cfg = {**first.cfg, "extract": {**(first.cfg.get("extract") or {}), "taps": taps[root]}}
        states = stage_states(upstream_cfg, [s.name for s in dag_order(["extract"])])
        if states and all(s == "complete" for s in states.values()):
            continue
        print(f"sweep: upstream of {root} (every stage through extract, taps {taps[root]}), once for its jobs")
        folder = sweep_dir / f"upstream-{i}"
        # Not per job: the fault switches of a test (faults.sweep_jobs) belong to the jobs.
        overrides = [o for o in first.overrides if override_key(o).split(".")[0] != "faults"]
        proc = start_process(job_command(overrides, cluster.address, folder, [tap_list, "stop_after=extract"]), folder)
        try:
            proc.wait()
        finally:
            proc.log_file.close()
        if proc.returncode != 0:
            print(tail(folder / "job.log", 12), file=sys.stderr)
            code = max(code, proc.returncode)
    return code
