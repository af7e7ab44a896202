"""Concurrent multirun sweeps: `python -m pipeline run -m KEY=a,b,c ...`, one job per combination.

Hydra expands the sweep (command line or `hydra.sweeper.params`) and hands the list of jobs to our
launcher (hydra_plugins/vidihand_launcher), which calls `run_sweep`. The sweep then:

1. plans: every job's plain config, the folders it writes (`decoders/{tap}/`, `predictions/{tap}/`,
   `evaluation/{tap}/`, `model/{tap}/`) and the Ray resources it asks for; two jobs that would write
   one folder, or that share a run tree but differ in a key that changes an upstream artifact, are
   refused before any work (exit 2);
2. joins the cluster (`ray.address`) or starts one private local Ray for the whole sweep, which every
   job joins: jobs share its CPUs and GPUs;
3. skips the jobs whose stages are all complete (a rerun runs only what is left);
4. runs the upstream work the jobs share once, first, per run tree: `stage=all stop_after=extract`
   with every tap of the sweep's jobs, so one extraction pass caches them all;
5. starts the jobs as separate processes (`python -m pipeline run <the job's overrides>`), as many at
   once as the cluster's free resources and `sweep.max_concurrent` allow, the rest queued; each job is
   exactly the command a serial multirun would have run, so its results are the same;
6. shows one progress display (done / running / queued, each running job's step and ETA) and keeps
   `{paths.root}/sweep.json` up to date, which `python -m pipeline status` reads.

A job that fails fails alone: the others run to the end and the sweep exits 1 naming it. A job
process dies with the sweep's driver (kill -9 included: the kernel signals it), and a rerun resumes
each unfinished job from its own checkpoint, as a single run would.

Why processes on one Ray cluster rather than Ray Tune or Hydra's Ray launcher: docs/sweeps.md.

The package, in the order of the steps: `plan` (1, 3), `upstream` (4), `launch` (5: the job
processes and the scheduler), `record` (sweep.json), `display` (6 and `status`'s view); `run_sweep`
here puts them together. Ray is started or joined by pipeline/runtime.py, as for a single run.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

from cache_schema.layout import SWEEP_SUMMARY, RunLayout
from pipeline.errors import PipelineError
from pipeline.runtime import ClusterInfo, Runtime
from pipeline.sweep.display import progress_lines, status_lines
from pipeline.sweep.launch import check_fits, job_command, job_overrides, schedule, stop_all, tail
from pipeline.sweep.plan import SweepJob, check_jobs, job_is_complete, plan_jobs, sweep_settings, sweep_taps
from pipeline.sweep.record import SWEEP_FILE, write_records
from pipeline.sweep.upstream import run_upstream, share_upstream

__all__ = [
    "COMMAND",
    "RESULT",
    "SweepJob",
    "check_jobs",
    "job_command",
    "job_overrides",
    "plan_jobs",
    "progress_lines",
    "run_sweep",
    "share_upstream",
    "status_lines",
    "sweep_settings",
    "sweep_taps",
    "write_records",
]

log = logging.getLogger("pipeline")

# The last sweep's exit code, read by pipeline/cli.py (Hydra discards what a launcher returns).
RESULT: dict[str, int] = {"code": 0}
# The CLI command being run (`run`, `status`, `report`): only `run`'s multiruns are sweeps of jobs.
COMMAND: dict[str, str] = {"name": "run"}


def run_sweep(entries: list[tuple[list[str], dict]], sweep_dir: Path) -> int:
    """Run a multirun's jobs concurrently on one Ray cluster; returns the exit code (0, 1 or 2)."""
    sweep_dir = Path(sweep_dir)
    jobs = plan_jobs(entries, sweep_dir)
    try:
        settings = sweep_settings(jobs)
        check_jobs(jobs)
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"sweep: {len(jobs)} job(s), logs under {sweep_dir}")
    for job in jobs:
        print(f"  #{job.num}: {job.label}")
    for job in jobs:
        try:
            if job_is_complete(job):
                job.state = "skipped"
                job.step = job.steps
        except Exception as exc:  # noqa: BLE001 — the job itself will report what is wrong
            log.debug("sweep: status of job #%d: %s", job.num, exc)
    skipped = [j for j in jobs if j.state == "skipped"]
    if skipped:
        print(f"sweep: {len(skipped)} job(s) complete already, skipped: {', '.join(f'#{j.num}' for j in skipped)}")
    todo = [j for j in jobs if j.state == "queued"]
    started = time.time()
    # The sweep's own driver runs no work: no runtime env, and no Ray logs to interleave with the display.
    runtime = Runtime({**(jobs[0].cfg.get("ray") or {}), "log_to_driver": False}, runs_work=False)
    cluster = ClusterInfo()
    state = "interrupted"
    try:
        if not todo:
            state = "finished"
            return 0
        cluster = runtime.cluster()  # joins ray.address, or starts one private local Ray
        try:
            check_fits(todo, cluster)
        except PipelineError as exc:
            state = "refused"
            print(f"error: {exc}", file=sys.stderr)
            return 2
        code = run_upstream(todo, sweep_dir, cluster)
        if code != 0:
            state = "finished"
            for job in todo:
                job.state, job.exit_code = "failed", code
            print(
                f"sweep: the shared upstream work failed (exit {code}; log under {sweep_dir}/upstream-*); "
                "no job was started. Fix it and rerun the same command",
                file=sys.stderr,
            )
            return code
        schedule(todo, jobs, settings, sweep_dir, started, cluster)
        state = "finished"
    except KeyboardInterrupt:
        stop_all(todo)
        print(
            "\nsweep interrupted; rerun the same command to resume every job (complete work is kept)", file=sys.stderr
        )
        return 130
    finally:
        write_records(jobs, sweep_dir, started, state, cluster)
        _write_summaries(jobs)
        runtime.shutdown()
    failed = [j for j in jobs if j.state == "failed"]
    done = [j for j in jobs if j.state in ("done", "skipped")]
    print(f"sweep: {len(done)} of {len(jobs)} job(s) complete; record: {jobs[0].root / SWEEP_FILE}")
    if failed:
        for job in failed:
            print(
                f"sweep: job #{job.num} ({job.label}) failed (exit {job.exit_code}); log: {job.log_dir / 'job.log'}",
                file=sys.stderr,
            )
            last = tail(job.log_dir / "job.log")
            if last:
                print("    " + last.replace("\n", "\n    "), file=sys.stderr)
        print("sweep: rerun the same command to run only the failed job(s)", file=sys.stderr)
        return 1
    return 0


def _write_summaries(jobs: list[SweepJob]) -> None:
    """`decoders/summary.md` of each run tree once all its jobs ended: concurrent jobs each rewrote it
    as they finished, and the last writer may not have seen the others' results."""
    from pipeline.decoder_summary import write_sweep_summary

    for root in {j.root for j in jobs}:
        layout = RunLayout.at(root)
        if layout.decoders.exists():
            try:
                write_sweep_summary(layout)
            except Exception as exc:  # noqa: BLE001 — a summary is a convenience, never a failure
                log.warning("sweep: could not rewrite %s: %s", layout.decoders / SWEEP_SUMMARY, exc)
