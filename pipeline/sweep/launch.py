"""A sweep's job processes and their scheduler: each job is `python -m pipeline run` with its
overrides, joined to the sweep's Ray cluster, started while the cluster's free resources and
`sweep.max_concurrent` allow it, polled for its training step, and stopped with the sweep."""

from __future__ import annotations

import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

from pipeline.errors import PipelineError
from pipeline.runtime import ClusterInfo
from pipeline.sweep.display import Display, progress_lines
from pipeline.sweep.plan import SweepJob, dotted, override_key
from pipeline.sweep.record import write_records

REPO = Path(__file__).resolve().parents[2]

# The job's overrides that the sweep sets itself for each job process.
OWN_KEYS = ("ray.address", "hydra.run.dir", "stop_after")


def _die_with_parent() -> None:
    """In the job's process before exec: SIGKILL it when the sweep's driver dies (kill -9 included)."""
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def job_command(overrides: list[str], address: str, run_dir: Path, extra: list[str] = ()) -> list[str]:
    """`python -m pipeline run` with the job's overrides, joined to the sweep's Ray cluster."""
    kept = [o for o in overrides if override_key(o) not in OWN_KEYS]
    extra_keys = {override_key(o) for o in extra}
    kept = [o for o in kept if override_key(o) not in extra_keys]
    return [
        sys.executable,
        "-m",
        "pipeline",
        "run",
        *kept,
        *extra,
        f"ray.address={address}",
        f"hydra.run.dir={run_dir}",
    ]


def job_overrides(job: SweepJob) -> list[str]:
    """The job's overrides; a test's fault switches only for the jobs `faults.sweep_jobs` names."""
    chosen = dotted(job.cfg, "faults.sweep_jobs")
    if chosen is None or job.num in [int(n) for n in chosen]:
        return [o for o in job.overrides if override_key(o) != "faults.sweep_jobs"]
    return [o for o in job.overrides if override_key(o).split(".")[0] != "faults"]


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *[p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]])
    return env


def start_process(command: list[str], log_dir: Path) -> subprocess.Popen:
    """Start `command` with its output in `log_dir/job.log`; it dies with this process."""
    log_dir.mkdir(parents=True, exist_ok=True)
    out = open(log_dir / "job.log", "ab")  # noqa: SIM115 — closed when the process is reaped
    out.write(f"$ python {shlex.join(command[1:])}\n".encode())
    out.flush()
    proc = subprocess.Popen(
        command, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, env=_env(), preexec_fn=_die_with_parent
    )
    proc.log_file = out  # type: ignore[attr-defined]
    return proc


def tail(path: Path, lines: int = 8) -> str:
    """The last non-empty `lines` of a job's log ('' when it cannot be read)."""
    try:
        text = path.read_text(errors="replace").replace("\r", "\n")
    except OSError:
        return ""
    kept = [line for line in text.splitlines() if line.strip()]
    return "\n".join(kept[-lines:])


def check_fits(jobs: list[SweepJob], cluster: ClusterInfo) -> None:
    """Refuse (PipelineError) a job that needs more CPUs or GPUs at once than the cluster has."""
    for job in jobs:
        if job.cpus > cluster.cpus or job.gpus > cluster.gpus:
            raise PipelineError(
                f"job #{job.num} ({job.label}) needs {job.cpus:g} CPU(s) and {job.gpus:g} GPU(s) at once "
                f"(train_decoder.num_workers x cpus_per_worker, predict.num_actors), the cluster has "
                f"{cluster.cpus:g} CPU(s) and {cluster.gpus:g} GPU(s); lower them or grow the cluster"
            )


def _poll_step(job: SweepJob) -> None:
    """The job's training step: its newest checkpoint (durable; a step folder every checkpoint_every)."""
    from vidihand.training.checkpoint import checkpoint_step

    try:
        step = checkpoint_step(job.decoder_dir)
    except Exception:  # noqa: BLE001 — a checkpoint being written: next poll
        return
    if step != job.step or not job.history:
        job.step = step
        job.history.append((time.time(), step))


def schedule(
    todo: list[SweepJob], jobs: list[SweepJob], settings: dict, sweep_dir: Path, started: float, cluster: ClusterInfo
) -> None:
    """Start queued jobs while they fit (free CPUs and GPUs, `sweep.max_concurrent`); wait for all."""
    from vidihand.training.checkpoint import checkpoint_step

    limit = settings["max_concurrent"] or len(todo)
    free = {"CPU": cluster.cpus, "GPU": cluster.gpus}
    display = Display()
    queue = list(todo)
    running: list[SweepJob] = []
    while queue or running:
        for job in list(queue):
            if len(running) >= limit:
                break
            if job.cpus <= free["CPU"] and job.gpus <= free["GPU"]:
                queue.remove(job)
                free["CPU"] -= job.cpus
                free["GPU"] -= job.gpus
                job.start_step = checkpoint_step(job.decoder_dir)
                job.step = job.start_step
                job.process = start_process(job_command(job_overrides(job), cluster.address, job.log_dir), job.log_dir)
                job.state, job.started = "running", time.time()
                running.append(job)
        for job in list(running):
            _poll_step(job)
            code = job.process.poll()
            if code is None:
                continue
            job.process.log_file.close()
            running.remove(job)
            free["CPU"] += job.cpus
            free["GPU"] += job.gpus
            job.exit_code, job.ended = code, time.time()
            job.state = "done" if code == 0 else "failed"
            _poll_step(job)
            print(f"sweep: job #{job.num} ({job.label}) {'finished' if code == 0 else f'failed (exit {code})'}")
        display.show(progress_lines(jobs))
        write_records(jobs, sweep_dir, started, "running", cluster)
        if queue or running:
            time.sleep(settings["poll_s"])


def stop_all(todo: list[SweepJob]) -> None:
    """Ctrl-C: every running job gets SIGINT (it keeps its checkpoints), then is waited for."""
    for job in todo:
        if job.process is not None and job.process.poll() is None:
            job.process.send_signal(signal.SIGINT)
    for job in todo:
        if job.process is not None:
            try:
                job.process.wait(timeout=60)
            except subprocess.TimeoutExpired:
                job.process.kill()
            job.exit_code = job.process.returncode
            if job.state == "running":
                job.state = "queued"  # not failed: a rerun resumes it
