"""The sweep record, `{paths.root}/sweep.json`: the last sweep that ran jobs in a run tree, kept up to
date while it runs (every job's state, step and ETA, the cluster), read by `python -m pipeline status`."""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

from cache_schema import artifact as art
from cache_schema.layout import RESULT_FILE
from cache_schema.storage import location
from pipeline.errors import PipelineError
from pipeline.runtime import ClusterInfo
from pipeline.sweep.plan import SweepJob

SWEEP_FILE = "sweep.json"  # under paths.root: the last sweep that ran jobs in this run tree


def job_record(job: SweepJob) -> dict:
    """One job's entry of sweep.json."""
    body = {
        "num": job.num,
        "label": job.label,
        "state": job.state,
        "exit_code": job.exit_code,
        "root": str(job.root),
        "tap": job.tap,
        "stage": job.stage,
        "overrides": job.overrides,
        "log": str(job.log_dir / "job.log"),
        "cpus": job.cpus,
        "gpus": job.gpus,
        "started": job.started,
        "ended": job.ended,
        "start_step": job.start_step,
        "step": job.step,
        "steps": job.steps,
        "eta_s": job.eta_s(),
    }
    result = job.decoder_dir / RESULT_FILE
    if result.exists():  # the training interval, from the decoder's own result
        trained = json.loads(result.read_text())
        ended = result.stat().st_mtime
        body["training"] = {"started": ended - float(trained["seconds"]), "ended": ended}
    return body


def write_records(jobs: list[SweepJob], sweep_dir: Path, started: float, state: str, cluster: ClusterInfo) -> None:
    """`sweep.json` in every run tree of the sweep (and in the multirun folder)."""
    counts = {s: sum(j.state == s for j in jobs) for s in ("done", "skipped", "running", "queued", "failed")}
    body = {
        "state": state,  # running | finished | interrupted | refused (a job does not fit the cluster)
        "driver": {"host": socket.gethostname(), "pid": os.getpid()},
        "started": started,
        "updated": time.time(),
        "multirun_dir": str(sweep_dir),
        "cluster": {"address": cluster.address, "cpus": cluster.cpus, "gpus": cluster.gpus},
        "counts": counts,
        "jobs": [job_record(j) for j in jobs],
    }
    text = json.dumps(body, indent=1)
    for root in {j.root for j in jobs} | {sweep_dir}:
        root.mkdir(parents=True, exist_ok=True)
        art.atomic_write_text(root / SWEEP_FILE, text)


def read_record(root: Path) -> dict | None:
    """The run tree's sweep.json, or None."""
    path = location(root) / SWEEP_FILE  # a folder or an object-store run tree
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise PipelineError(f"{path}: unreadable sweep record ({exc}); it is rewritten by the next sweep") from None


def driver_alive(body: dict) -> bool:
    """Whether the sweep that wrote this record still runs: its process on this host, else its heartbeat."""
    driver = body.get("driver") or {}
    if driver.get("host") != socket.gethostname():
        return time.time() - float(body.get("updated", 0)) < 60  # another host: by its heartbeat
    try:
        os.kill(int(driver.get("pid", -1)), 0)
    except (OSError, ValueError):
        return False
    return True
