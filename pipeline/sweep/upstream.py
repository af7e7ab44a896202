"""The upstream work a sweep's jobs share (every stage before the decoder: segments ... features),
built once per run tree before any job starts, with every tap of its jobs; run trees whose upstream
config is the same share one upstream through a reference object (`upstream.json`)."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any

from cache_schema.layout import UPSTREAM_FOLDERS, UPSTREAM_REF, RunLayout, upstream_owner, write_upstream_owner
from cache_schema.storage import Location
from pipeline.runtime import ClusterInfo
from pipeline.sweep.launch import job_command, start_process, tail
from pipeline.sweep.plan import SweepJob, override_key, sweep_taps, upstream_view


def upstream_folders(cfg: dict) -> list[Location]:
    """The shared artifacts of a run tree: every folder a stage before the decoder writes, in the
    tree itself (not where a reference of the tree points). The synthetic MANO pair is not among
    them: a pure function of its seed, each tree writes its own on first use (stages/common.py)."""
    root = RunLayout.of(cfg).root
    return [root / name for name in UPSTREAM_FOLDERS]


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


def share_upstream(todo: list[SweepJob]) -> dict[Location, Location]:
    """{run tree: the run tree whose upstream it uses}: jobs in run trees of their own (an ablation
    each, `paths.root='runs/x_${decoder.model.fusion}'`) whose upstream config is the same share one
    upstream: the first tree builds it, each other tree gets a reference object naming it
    (`upstream.json`, cache_schema/layout.py), which `RunLayout` follows for the upstream folders;
    no symbolic links, so a bucket shares as a disk does (provenance holds no paths). A tree that
    already holds an upstream folder of its own keeps all of its own; one that already names an
    owner keeps that owner."""
    by_upstream: dict[str, Location] = {}
    shared: dict[Location, Location] = {}
    for job in todo:
        if job.root in shared or job.stage != "all":
            continue
        view = _under_root({k: v for k, v in upstream_view(job.cfg).items() if k != "paths"}, str(job.root))
        owner = by_upstream.setdefault(json.dumps(view, sort_keys=True, default=str), job.root)
        shared[job.root] = owner
        if owner == job.root:
            continue
        named = upstream_owner(job.root)
        if named is not None:
            shared[job.root] = named  # shared by an earlier sweep: kept, whichever tree it names
            continue
        if any(f.exists() or f.is_symlink() for f in upstream_folders(job.cfg)):
            shared[job.root] = job.root  # its own upstream (complete or not): built in place
            continue
        write_upstream_owner(job.root, owner)
        print(f"sweep: {job.root} uses the upstream of {owner} ({', '.join(UPSTREAM_FOLDERS)}: {UPSTREAM_REF})")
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
            taps[owner] = list(dict.fromkeys([*taps.get(owner, []), *taps[root]]))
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
