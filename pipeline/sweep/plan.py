"""A sweep's plan: every job's plain config, its label, the Ray resources it asks for, the run trees
it writes and which sweeps are refused before any work; and which jobs are complete already."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cache_schema.layout import RunLayout
from pipeline.errors import PipelineError
from pipeline.resources import worker_range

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


def override_key(override: str) -> str:
    """The dotted key an override sets: `+faults.x=1` -> `faults.x`."""
    return override.split("=", 1)[0].lstrip("+~")


def _value(override: str) -> str:
    return override.split("=", 1)[1] if "=" in override else ""


def job_label(overrides: list[str], varying: set[str]) -> str:
    """The swept values of one job, e.g. `decoder.tap=L8_s7 decoder.model.fusion=false`."""
    return " ".join(o for o in overrides if override_key(o) in varying) or "(the only job)"


def dotted(cfg: dict, key: str) -> Any:
    """`cfg`'s value at a dotted key (`decoder.train.steps`), None where any part is absent."""
    node: Any = cfg
    for part in key.split("."):
        node = node.get(part) if isinstance(node, dict) else None
    return node


def job_resources(cfg: dict) -> tuple[float, float]:
    """(CPUs, GPUs) a job holds at its peak: its decoder's Ray Train workers or its predict actors."""
    train = cfg.get("train_decoder") or {}
    workers = worker_range(train.get("num_workers", 1))[1]  # an elastic range at its peak
    train_cpus = workers * float(train.get("cpus_per_worker", 1))
    train_gpus = float(workers) if train.get("use_gpu") else 0.0
    predict = cfg.get("predict") or {}
    actors = int(predict.get("num_actors", 1))
    predict_cpus = actors * float(predict.get("num_cpus", 1))
    predict_gpus = actors * float(predict.get("num_gpus", 0) or 0)
    return max(train_cpus, predict_cpus), max(train_gpus, predict_gpus)


def upstream_view(cfg: dict) -> dict:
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
        differ = _differing_keys(upstream_view(first.cfg), upstream_view(job.cfg))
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
            values.setdefault(override_key(o), set()).add(_value(o))
    # A key swept in some jobs only (or set to different values) labels each job.
    varying = {
        k
        for k, v in values.items()
        if len(v) > 1 or sum(override_key(o) == k for e in entries for o in e[0]) < len(entries)
    }
    jobs = []
    for num, (overrides, cfg) in enumerate(entries):
        cpus, gpus = job_resources(cfg)
        job = SweepJob(num, list(overrides), cfg, sweep_dir / str(num), job_label(overrides, varying), cpus, gpus)
        job.steps = int(dotted(cfg, "decoder.train.steps") or 0)
        jobs.append(job)
    return jobs


def sweep_settings(jobs: list[SweepJob]) -> dict:
    """`sweep.*` of the jobs (one value for the whole sweep: the first job's)."""
    from pipeline.settings import int_problem

    s = dict(jobs[0].cfg.get("sweep") or {})
    limit = s.get("max_concurrent")
    if limit is not None:
        problem = int_problem("sweep.max_concurrent", limit, 1)
        if problem:
            raise PipelineError(problem + " (null: as many jobs as the cluster holds)")
    poll = s.get("poll_s", 1.0)
    if isinstance(poll, bool) or not isinstance(poll, (int, float)) or poll <= 0:
        raise PipelineError(f"sweep.poll_s={poll!r} is not a positive number of seconds")
    return {"max_concurrent": limit, "poll_s": float(poll)}


def sweep_taps(jobs: list[SweepJob]) -> dict[Path, list[str]]:
    """Per run tree: every tap its jobs decode or extract, in first-seen order."""
    taps: dict[Path, list[str]] = {}
    for job in jobs:
        listed = list(dotted(job.cfg, "extract.taps") or dotted(job.cfg, "backbone.default_taps") or [])
        for tap in [*listed, job.tap]:
            if tap not in taps.setdefault(job.root, []):
                taps[job.root].append(tap)
    return taps


def job_is_complete(job: SweepJob) -> bool:
    """Whether the job would find nothing to do: every per-job stage it runs is complete.

    Its shared upstream stages are checked once per run tree (pipeline/sweep/upstream.py); a decoder
    trained on features that changed since is stale, not complete, so a skipped job never hides
    stale work."""
    from pipeline.dag import stage_states

    names = list(PER_JOB_STAGES) if job.stage == "all" else [job.stage]
    states = {k: v for k, v in stage_states(job.cfg, names).items() if k in names}
    return bool(states) and all(s == "complete" for s in states.values())
