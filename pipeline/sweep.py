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
"""

from __future__ import annotations

import json
import logging
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cache_schema import artifact as art
from cache_schema.layout import RESULT_FILE, RunLayout
from cache_schema.storage import location
from pipeline.errors import PipelineError

log = logging.getLogger("pipeline")

SWEEP_FILE = "sweep.json"  # under paths.root: the last sweep that ran jobs in this run tree
REPO = Path(__file__).resolve().parent.parent

# The stages whose artifacts are keyed by the job's decoder tap: each job writes its own. Every other
# stage of `stage=all` builds an artifact the jobs of one run tree share (segments ... features).
PER_JOB_STAGES = ("train_decoder", "predict", "evaluate", "export")
# Config keys only per-job stages read: jobs of one run tree may differ in these and nothing else.
PER_JOB_KEYS = (
    "decoder",
    "train_decoder",
    "predict",
    "evaluate",
    "export",
    "infer",
    "stage",
    "sweep",
    "report",
    "faults",
    "ablation_name",
)
# Keys that describe how a job runs, not what it builds.
RUN_KEYS = ("ray", "log_level", "lock_stale_after_s", "force", "allow_partial_upstream", "stop_after")
# The job's overrides that the sweep sets itself for each job process.
OWN_KEYS = ("ray.address", "hydra.run.dir", "stop_after")

# The last sweep's exit code, read by pipeline/cli.py (Hydra discards what a launcher returns).
RESULT: dict[str, int] = {"code": 0}
# The CLI command being run (`run`, `status`, `report`): only `run`'s multiruns are sweeps of jobs.
COMMAND: dict[str, str] = {"name": "run"}


@dataclass
class SweepJob:
    """One job of the sweep: its overrides, its plain config and what the sweep knows of it."""

    num: int
    overrides: list[str]
    cfg: dict
    log_dir: Path
    label: str = ""
    cpus: float = 1.0
    gpus: float = 0.0
    state: str = "queued"  # queued | running | done | failed | skipped (complete before this sweep)
    exit_code: int | None = None
    started: float | None = None
    ended: float | None = None
    start_step: int | None = None  # the checkpoint it resumed from (0: a fresh start)
    step: int = 0
    steps: int = 0
    history: list = field(default_factory=list)  # (time, step) samples for the ETA
    process: Any = None

    @property
    def root(self) -> Path:
        return RunLayout.of(self.cfg).root

    @property
    def tap(self) -> str:
        return str(self.cfg["decoder"]["tap"])

    @property
    def stage(self) -> str:
        return str(self.cfg.get("stage", "all"))

    @property
    def decoder_dir(self) -> Path:
        return RunLayout.of(self.cfg).decoder(self.tap)

    def eta_s(self) -> float | None:
        """Seconds to the last training step at the rate of the steps seen so far in this sweep."""
        if len(self.history) < 2 or self.step >= self.steps:
            return None
        (t0, s0), (t1, s1) = self.history[0], self.history[-1]
        if s1 <= s0 or t1 <= t0:
            return None
        return (self.steps - s1) * (t1 - t0) / (s1 - s0)

    def record(self) -> dict:
        """This job's entry of sweep.json."""
        body = {
            "num": self.num,
            "label": self.label,
            "state": self.state,
            "exit_code": self.exit_code,
            "root": str(self.root),
            "tap": self.tap,
            "stage": self.stage,
            "overrides": self.overrides,
            "log": str(self.log_dir / "job.log"),
            "cpus": self.cpus,
            "gpus": self.gpus,
            "started": self.started,
            "ended": self.ended,
            "start_step": self.start_step,
            "step": self.step,
            "steps": self.steps,
            "eta_s": self.eta_s(),
        }
        result = self.decoder_dir / RESULT_FILE
        if result.exists():  # the training interval, from the decoder's own result
            trained = json.loads(result.read_text())
            ended = result.stat().st_mtime
            body["training"] = {"started": ended - float(trained["seconds"]), "ended": ended}
        return body


# --------------------------------------------------------------------------- planning


def _key(override: str) -> str:
    return override.split("=", 1)[0].lstrip("+~")


def _value(override: str) -> str:
    return override.split("=", 1)[1] if "=" in override else ""


def job_label(overrides: list[str], varying: set[str]) -> str:
    """The swept values of one job, e.g. `decoder.tap=L8_s7 decoder.model.fusion=false`."""
    return " ".join(o for o in overrides if _key(o) in varying) or "(the only job)"


def _get(cfg: dict, dotted: str) -> Any:
    node: Any = cfg
    for part in dotted.split("."):
        node = node.get(part) if isinstance(node, dict) else None
    return node


def job_resources(cfg: dict) -> tuple[float, float]:
    """(CPUs, GPUs) a job holds at its peak: its decoder's Ray Train workers or its predict actors."""
    train = cfg.get("train_decoder") or {}
    workers = int(train.get("num_workers", 1))
    train_cpus = workers * float(train.get("cpus_per_worker", 1))
    train_gpus = float(workers) if train.get("use_gpu") else 0.0
    predict = cfg.get("predict") or {}
    actors = int(predict.get("num_actors", 1))
    predict_cpus = actors * float(predict.get("num_cpus", 1))
    predict_gpus = actors * float(predict.get("num_gpus", 0) or 0)
    return max(train_cpus, predict_cpus), max(train_gpus, predict_gpus)


def _upstream_view(cfg: dict) -> dict:
    """The part of a job's config that decides its run tree's shared (upstream) artifacts."""
    view = {k: v for k, v in cfg.items() if k not in PER_JOB_KEYS + RUN_KEYS}
    if isinstance(view.get("extract"), dict):  # the sweep extracts every job's tap together
        view["extract"] = {k: v for k, v in view["extract"].items() if k != "taps"}
    return view


def _differing_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _differing_keys(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [prefix.rstrip(".")]


def check_jobs(jobs: list[SweepJob]) -> None:
    """Refuse (PipelineError, exit 2) a sweep in which two jobs would write one artifact."""
    writers: dict[Path, SweepJob] = {}
    problems = []
    for job in jobs:
        layout = RunLayout.of(job.cfg)
        for folder in (layout.decoder(job.tap), layout.predictions(job.tap), layout.evaluation(job.tap)):
            other = writers.setdefault(folder, job)
            if other is not job:
                problems.append(
                    f"jobs #{other.num} ({other.label}) and #{job.num} ({job.label}) would both write {folder}"
                )
                break
    if problems:
        raise PipelineError(
            "this sweep would have two jobs write one artifact:\n  "
            + "\n  ".join(problems)
            + "\nA decoder folder is per tap and run tree: give each variant its own run tree, e.g. "
            "paths.root='runs/ablate_${ablation_name}' with ablation=none,no_fusion,... (the sweep builds their "
            "shared upstream once; docs/sweeps.md)"
        )
    first_of_root: dict[Path, SweepJob] = {}
    for job in jobs:
        first = first_of_root.setdefault(job.root, job)
        differ = _differing_keys(_upstream_view(first.cfg), _upstream_view(job.cfg))
        if differ:
            raise PipelineError(
                f"jobs #{first.num} ({first.label}) and #{job.num} ({job.label}) share paths.root={job.root} "
                f"but differ in {', '.join(differ[:6])}, which change(s) an upstream artifact (segments ... "
                "features) they would both build; give each its own paths.root (docs/sweeps.md)"
            )


def plan_jobs(entries: list[tuple[list[str], dict]], sweep_dir: Path) -> list[SweepJob]:
    """SweepJobs from Hydra's expansion: (the job's overrides, its plain config), in sweep order."""
    values: dict[str, set[str]] = {}
    for overrides, _ in entries:
        for o in overrides:
            values.setdefault(_key(o), set()).add(_value(o))
    # A key swept in some jobs only (or set to different values) labels each job.
    varying = {
        k for k, v in values.items() if len(v) > 1 or sum(_key(o) == k for e in entries for o in e[0]) < len(entries)
    }
    jobs = []
    for num, (overrides, cfg) in enumerate(entries):
        cpus, gpus = job_resources(cfg)
        job = SweepJob(num, list(overrides), cfg, sweep_dir / str(num), job_label(overrides, varying), cpus, gpus)
        job.steps = int(_get(cfg, "decoder.train.steps") or 0)
        jobs.append(job)
    return jobs


def sweep_settings(jobs: list[SweepJob]) -> dict:
    """`sweep.*` of the jobs (one value for the whole sweep: the first job's)."""
    from pipeline.settings import _int

    s = dict(jobs[0].cfg.get("sweep") or {})
    limit = s.get("max_concurrent")
    if limit is not None:
        problem = _int("sweep.max_concurrent", limit, 1)
        if problem:
            raise PipelineError(problem + " (null: as many jobs as the cluster holds)")
    poll = s.get("poll_s", 1.0)
    if isinstance(poll, bool) or not isinstance(poll, (int, float)) or poll <= 0:
        raise PipelineError(f"sweep.poll_s={poll!r} is not a positive number of seconds")
    return {"max_concurrent": limit, "poll_s": float(poll)}


# --------------------------------------------------------------------------- what is already done


def _stage_states(cfg: dict, names: list[str] | None) -> dict[str, str]:
    """{stage: state} of the stages `stage=all` would run (or of `names`), as `status` reports them."""
    import stages  # noqa: F401 — registers the stages
    from pipeline.context import RunContext
    from pipeline.stage import REGISTRY, dag_order

    ctx = RunContext(cfg)
    states = {}
    for stage in [s for s in dag_order(names) if s.name in names] if names else dag_order():
        if any(u not in REGISTRY for u in stage.upstream_for(ctx)):
            continue  # skipped by the job as well (a stage this checkout lacks)
        try:
            states[stage.name] = stage.status(ctx).state
        except Exception:  # noqa: BLE001 — not plannable yet (upstream missing): not complete
            states[stage.name] = "missing"
    return states


def job_is_complete(job: SweepJob) -> bool:
    """Whether the job would find nothing to do: every per-job stage it runs is complete.

    Its shared upstream stages are checked once per run tree (`_run_upstream`); a decoder trained on
    features that changed since is stale, not complete, so a skipped job never hides stale work."""
    names = list(PER_JOB_STAGES) if job.stage == "all" else [job.stage]
    states = {k: v for k, v in _stage_states(job.cfg, names).items() if k in names}
    return bool(states) and all(s == "complete" for s in states.values())


def sweep_taps(jobs: list[SweepJob]) -> dict[Path, list[str]]:
    """Per run tree: every tap its jobs decode or extract, in first-seen order."""
    taps: dict[Path, list[str]] = {}
    for job in jobs:
        listed = list(_get(job.cfg, "extract.taps") or _get(job.cfg, "backbone.default_taps") or [])
        for tap in [*listed, job.tap]:
            if tap not in taps.setdefault(job.root, []):
                taps[job.root].append(tap)
    return taps


# --------------------------------------------------------------------------- job processes


def _die_with_parent() -> None:
    """In the job's process before exec: SIGKILL it when the sweep's driver dies (kill -9 included)."""
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)


def job_command(overrides: list[str], address: str, run_dir: Path, extra: list[str] = ()) -> list[str]:
    """`python -m pipeline run` with the job's overrides, joined to the sweep's Ray cluster."""
    kept = [o for o in overrides if _key(o) not in OWN_KEYS]
    extra_keys = {_key(o) for o in extra}
    kept = [o for o in kept if _key(o) not in extra_keys]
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


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *[p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]])
    return env


def start_process(command: list[str], log_dir: Path) -> subprocess.Popen:
    log_dir.mkdir(parents=True, exist_ok=True)
    out = open(log_dir / "job.log", "ab")  # noqa: SIM115 — closed when the process is reaped
    out.write(f"$ python {shlex.join(command[1:])}\n".encode())
    out.flush()
    proc = subprocess.Popen(
        command, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, env=_env(), preexec_fn=_die_with_parent
    )
    proc.log_file = out  # type: ignore[attr-defined]
    return proc


def _tail(path: Path, lines: int = 8) -> str:
    try:
        text = path.read_text(errors="replace").replace("\r", "\n")
    except OSError:
        return ""
    kept = [line for line in text.splitlines() if line.strip()]
    return "\n".join(kept[-lines:])


# --------------------------------------------------------------------------- Ray


class SweepCluster:
    """The Ray cluster the jobs share: joined (`ray.address`), or one private local instance."""

    def __init__(self, ray_cfg: dict):
        self.cfg = dict(ray_cfg or {})
        self.address = ""
        self.cpus = 0.0
        self.gpus = 0.0

    def start(self) -> None:
        import ray

        kwargs: dict[str, Any] = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
        if self.cfg.get("address"):
            ray.init(address=self.cfg["address"], **kwargs)
        else:
            for key in ("num_cpus", "num_gpus"):
                if self.cfg.get(key) is not None:
                    kwargs[key] = int(self.cfg[key])
            if self.cfg.get("object_store_memory"):
                kwargs["object_store_memory"] = int(self.cfg["object_store_memory"])
            # As pipeline/runtime.py: never join a Ray that happens to run here. This instance's
            # processes end with this driver (Ray ties them to it), and the jobs with them.
            ray.init(address="local", **kwargs)
        self.address = ray.get_runtime_context().gcs_address
        total = ray.cluster_resources()
        self.cpus, self.gpus = float(total.get("CPU", 0)), float(total.get("GPU", 0))

    def stop(self) -> None:
        import ray

        if ray.is_initialized():
            ray.shutdown()


def check_fits(jobs: list[SweepJob], cluster: SweepCluster) -> None:
    for job in jobs:
        if job.cpus > cluster.cpus or job.gpus > cluster.gpus:
            raise PipelineError(
                f"job #{job.num} ({job.label}) needs {job.cpus:g} CPU(s) and {job.gpus:g} GPU(s) at once "
                f"(train_decoder.num_workers x cpus_per_worker, predict.num_actors), the cluster has "
                f"{cluster.cpus:g} CPU(s) and {cluster.gpus:g} GPU(s); lower them or grow the cluster"
            )


# --------------------------------------------------------------------------- the sweep record


def write_records(jobs: list[SweepJob], sweep_dir: Path, started: float, state: str, cluster: SweepCluster) -> None:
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
        "jobs": [j.record() for j in jobs],
    }
    text = json.dumps(body, indent=1)
    for root in {j.root for j in jobs} | {sweep_dir}:
        root.mkdir(parents=True, exist_ok=True)
        art.atomic_write_text(root / SWEEP_FILE, text)


def _fmt_eta(seconds: float | None) -> str:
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
        phase = f"step {job.step}/{job.steps} {_fmt_eta(job.eta_s())}"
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


# --------------------------------------------------------------------------- the sweep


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
    cluster = SweepCluster(jobs[0].cfg.get("ray") or {})
    state = "interrupted"
    try:
        if not todo:
            state = "finished"
            return 0
        cluster.start()
        try:
            check_fits(todo, cluster)
        except PipelineError as exc:
            state = "refused"
            print(f"error: {exc}", file=sys.stderr)
            return 2
        code = _run_upstream(todo, sweep_dir, cluster)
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
        _schedule(todo, jobs, settings, sweep_dir, started, cluster)
        state = "finished"
    except KeyboardInterrupt:
        _stop_all(todo)
        print(
            "\nsweep interrupted; rerun the same command to resume every job (complete work is kept)", file=sys.stderr
        )
        return 130
    finally:
        write_records(jobs, sweep_dir, started, state, cluster)
        _write_summaries(jobs)
        cluster.stop()
    failed = [j for j in jobs if j.state == "failed"]
    done = [j for j in jobs if j.state in ("done", "skipped")]
    print(f"sweep: {len(done)} of {len(jobs)} job(s) complete; record: {jobs[0].root / SWEEP_FILE}")
    if failed:
        for job in failed:
            print(
                f"sweep: job #{job.num} ({job.label}) failed (exit {job.exit_code}); log: {job.log_dir / 'job.log'}",
                file=sys.stderr,
            )
            tail = _tail(job.log_dir / "job.log")
            if tail:
                print("    " + tail.replace("\n", "\n    "), file=sys.stderr)
        print("sweep: rerun the same command to run only the failed job(s)", file=sys.stderr)
        return 1
    return 0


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
        view = _under_root({k: v for k, v in _upstream_view(job.cfg).items() if k != "paths"}, str(job.root))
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


def _run_upstream(todo: list[SweepJob], sweep_dir: Path, cluster: SweepCluster) -> int:
    """Per run tree, once: every stage before the decoder, with every tap of the tree's jobs (and of
    the jobs of the trees that share its upstream)."""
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
        from pipeline.stage import dag_order

        states = _stage_states(upstream_cfg, [s.name for s in dag_order(["extract"])])
        if states and all(s == "complete" for s in states.values()):
            continue
        print(f"sweep: upstream of {root} (every stage through extract, taps {taps[root]}), once for its jobs")
        folder = sweep_dir / f"upstream-{i}"
        # Not per job: the fault switches of a test (faults.sweep_jobs) belong to the jobs.
        overrides = [o for o in first.overrides if _key(o).split(".")[0] != "faults"]
        proc = start_process(job_command(overrides, cluster.address, folder, [tap_list, "stop_after=extract"]), folder)
        try:
            proc.wait()
        finally:
            proc.log_file.close()
        if proc.returncode != 0:
            print(_tail(folder / "job.log", 12), file=sys.stderr)
            code = max(code, proc.returncode)
    return code


def _job_overrides(job: SweepJob) -> list[str]:
    """The job's overrides; a test's fault switches only for the jobs `faults.sweep_jobs` names."""
    chosen = _get(job.cfg, "faults.sweep_jobs")
    if chosen is None or job.num in [int(n) for n in chosen]:
        return [o for o in job.overrides if _key(o) != "faults.sweep_jobs"]
    return [o for o in job.overrides if _key(o).split(".")[0] != "faults"]


def _schedule(
    todo: list[SweepJob], jobs: list[SweepJob], settings: dict, sweep_dir: Path, started: float, cluster: SweepCluster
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
                job.process = start_process(job_command(_job_overrides(job), cluster.address, job.log_dir), job.log_dir)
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


def _stop_all(todo: list[SweepJob]) -> None:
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


def _write_summaries(jobs: list[SweepJob]) -> None:
    """`decoders/summary.md` of each run tree once all its jobs ended: concurrent jobs each rewrote it
    as they finished, and the last writer may not have seen the others' results."""
    from stages.train_decoder import write_sweep_summary

    for root in {j.root for j in jobs}:
        layout = RunLayout(root)
        if layout.decoders.exists():
            try:
                write_sweep_summary(layout)
            except Exception as exc:  # noqa: BLE001 — a summary is a convenience, never a failure
                log.warning("sweep: could not rewrite %s: %s", layout.decoders / "summary.md", exc)


# --------------------------------------------------------------------------- status


def read_record(root: Path) -> dict | None:
    """The run tree's sweep.json, or None."""
    path = location(root) / SWEEP_FILE  # a folder or an object-store run tree
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise PipelineError(f"{path}: unreadable sweep record ({exc}); it is rewritten by the next sweep") from None


def _driver_alive(body: dict) -> bool:
    driver = body.get("driver") or {}
    if driver.get("host") != socket.gethostname():
        return time.time() - float(body.get("updated", 0)) < 60  # another host: by its heartbeat
    try:
        os.kill(int(driver.get("pid", -1)), 0)
    except (OSError, ValueError):
        return False
    return True


def status_lines(root: Path) -> list[str]:
    """`status`'s view of the last sweep in this run tree (empty when none ran here)."""
    body = read_record(root)
    if body is None:
        return []
    state = body.get("state", "?")
    if state == "running" and not _driver_alive(body):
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
            detail += f", step {job.get('step', 0)}/{job.get('steps', 0)} {_fmt_eta(job.get('eta_s'))}"
        elif job["state"] == "failed":
            detail += f" (exit {job.get('exit_code')}; log {job.get('log')})"
        lines.append(f"  #{job['num']} {job['label']}: {detail}")
    return lines
