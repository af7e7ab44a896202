"""What a sweep shows: its progress while it runs (done / running / queued, each running job's step
and ETA) and `status`'s view of the last sweep recorded in a run tree."""

from __future__ import annotations

import re
import sys
from pathlib import Path

from cache_schema.layout import RESULT_FILE
from pipeline.sweep.plan import SweepJob
from pipeline.sweep.record import driver_alive, read_record


def fmt_eta(seconds: float | None) -> str:
    """`ETA h:mm:ss`, or `ETA —` when no rate is known yet."""
    if seconds is None:
        return "ETA —"
    seconds = int(seconds)
    return f"ETA {seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


def progress_lines(jobs: list[SweepJob]) -> list[str]:
    """The sweep's display: one summary line, then one line per running job."""
    done = sum(j.state in ("done", "skipped") for j in jobs)
    failed = sum(j.state == "failed" for j in jobs)
    running = [j for j in jobs if j.state == "running"]
    queued = sum(j.state == "queued" for j in jobs)
    lines = [f"sweep: {done}/{len(jobs)} done, {len(running)} running, {queued} queued, {failed} failed"]
    for job in running:
        phase = f"step {job.step}/{job.steps} {fmt_eta(job.eta_s())}"
        if (job.decoder_dir / RESULT_FILE).exists():
            phase = f"trained ({job.steps} steps); predict / evaluate / export"
        lines.append(f"  #{job.num} {job.label}: {phase}")
    return lines


class Display:
    """One progress display: rewritten in place on a terminal, a line per change otherwise."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.shown = 0
        self.last = ""

    def show(self, lines: list[str]) -> None:
        text = "\n".join(lines)
        if self.tty:
            up = f"\x1b[{self.shown}F" if self.shown else ""
            self.stream.write(up + "".join(f"\x1b[2K{line}\n" for line in lines))
            self.shown = len(lines)
        else:  # a log: a new block when a job moves, not each time an ETA ticks
            moved = re.sub(r"ETA \S+", "", text)
            if moved == self.last:
                return
            self.stream.write(text + "\n")
            self.last = moved
        self.stream.flush()


def status_lines(root: Path) -> list[str]:
    """`status`'s view of the last sweep in this run tree (empty when none ran here)."""
    body = read_record(root)
    if body is None:
        return []
    state = body.get("state", "?")
    if state == "running" and not driver_alive(body):
        state = "interrupted (its driver is gone; rerun the sweep's command to resume)"
    counts = body.get("counts", {})
    head = (
        f"sweep ({state}, {Path(body.get('multirun_dir', '')).name}): "
        f"{counts.get('done', 0) + counts.get('skipped', 0)}/{len(body.get('jobs', []))} done, "
        f"{counts.get('running', 0)} running, {counts.get('queued', 0)} queued, {counts.get('failed', 0)} failed"
    )
    lines = [head]
    for job in body.get("jobs", []):
        detail = job["state"]
        if job["state"] == "running":
            detail += f", step {job.get('step', 0)}/{job.get('steps', 0)} {fmt_eta(job.get('eta_s'))}"
        elif job["state"] == "failed":
            detail += f" (exit {job.get('exit_code')}; log {job.get('log')})"
        lines.append(f"  #{job['num']} {job['label']}: {detail}")
    return lines
