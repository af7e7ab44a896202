"""What a job asks of the Ray cluster, checked against what the cluster has before any stage runs.

Each stage asks for a number of units, each with the same resources: Ray Train workers
(`finetune` per phase, `train_decoder`: `workers × {CPU: cpus_per_worker, GPU: 1 if use_gpu}`),
a pool of model-holding actors (`encode`, `extract`, `predict`, `infer`:
`num_actors × {CPU: num_cpus, GPU: num_gpus}`), or one task at a time (`decode`, `render`: a
task that no node can hold never runs). Stages run one after another, so each ask is checked on
its own against the cluster: the live one (`ray.cluster_resources()`), grown to
`ray.max_resources` where an autoscaler may add nodes (docs/cluster.md).

An ask that cannot be placed would wait forever: Ray Train waits for its placement group, and
the actor pool (pipeline/runtime.py `map_actors`) hands every actor an item as soon as it is
created, so an actor that never finds room holds its item and the stage never finishes. Such an
ask is refused (exit 2) naming the stage, the ask, what the cluster has and the largest value
that works; for Ray Train the suggestion keeps the global batch and the micro-batch per worker
(vidihand/training/batching.py), adding gradient accumulation instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from pipeline.errors import PipelineError

TRAIN_STAGES = ("finetune", "train_decoder")


def worker_range(value: Any) -> tuple[int, int]:
    """A Ray Train stage's worker setting as (min, max): `N` is (N, N), `[min, max]` an elastic
    range (Ray Train's `(min_workers, max_workers)`). pipeline/settings.py has validated it."""
    if isinstance(value, (list, tuple)):
        low, high = value
        return int(low), int(high)
    return int(value), int(value)


def fit_workers(value: Any) -> int | tuple[int, int]:
    """A worker setting as `Runtime.fit` takes it: N, or Ray Train's elastic `(min, max)`."""
    low, high = worker_range(value)
    return low if low == high else (low, high)


@dataclass(frozen=True)
class Batch:
    """A Ray Train loop's global batch as the config gives it (`batch_size`, `grad_accum`, `micro_batch`)."""

    key: str  # the loop's settings, e.g. finetune.phases.joint
    global_batch: int
    grad_accum: int | None
    micro_batch: int | None
    accum_key: str  # where grad_accum is set, e.g. finetune.phases.joint.grad_accum

    def micro(self, workers: int) -> int:
        """Segments per worker and forward pass with `workers` workers (the config's numbers)."""
        if self.micro_batch is not None:
            return self.micro_batch
        return self.global_batch // (workers * (self.grad_accum or 1))


@dataclass(frozen=True)
class Ask:
    """`count` units of one stage, each asking `per_unit` resources."""

    stage: str  # how the message names it: "finetune phase joint", "extract"
    unit: str  # workers | actors | task
    count: int
    per_unit: dict[str, float]
    count_key: str  # the setting that sets `count`, e.g. finetune.phase_workers.joint
    batch: Batch | None = None
    total: dict[str, float] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "total", {k: v * self.count for k, v in self.per_unit.items() if v})


def _number(value: Any, default: float) -> float:
    return float(default if value is None else value)


def _enabled(value: Any) -> bool:
    from pipeline.context import parse_bool

    return parse_bool("finetune.enabled", value)


def train_asks(cfg: dict, name: str) -> list[Ask]:
    """The Ray Train workers of `finetune` (one ask per phase of `finetune.order`) or `train_decoder`."""
    if name == "train_decoder":
        s = cfg.get("train_decoder") or {}
        train = (cfg.get("decoder") or {}).get("train") or {}
        per = {"CPU": _number(s.get("cpus_per_worker"), 1), "GPU": 1.0 if s.get("use_gpu") else 0.0}
        # An elastic range starts once its minimum is placed: that is what must fit.
        workers = worker_range(s.get("num_workers", 1))[0]
        batch = None
        if "batch_size" in train:
            batch = Batch(
                "decoder.train", int(train["batch_size"]), train.get("grad_accum"), train.get("micro_batch"),
                "decoder.train.grad_accum",
            )  # fmt: skip
        return [Ask("train_decoder", "workers", workers, per, "train_decoder.num_workers", batch)]
    ft = cfg.get("finetune") or {}
    if not _enabled(ft.get("enabled", True)) or not isinstance(ft.get("phases"), dict):
        return []
    per = {"CPU": _number(ft.get("cpus_per_worker"), 1), "GPU": 1.0 if ft.get("use_gpu") else 0.0}
    per_phase = ft.get("phase_workers") or {}
    asks = []
    for phase in ft.get("order") or list(ft["phases"]):
        settings = ft["phases"].get(phase)
        if not isinstance(settings, dict):
            continue  # the stage's own config check names it
        if per_phase.get(phase) is not None:
            workers, key = worker_range(per_phase[phase])[0], f"finetune.phase_workers.{phase}"
        else:
            workers, key = worker_range(ft.get("num_workers", 1))[0], "finetune.num_workers"
        batch = None
        if "batch_size" in settings:
            batch = Batch(
                f"finetune.phases.{phase}", int(settings["batch_size"]), settings.get("grad_accum"),
                settings.get("micro_batch"), f"finetune.phases.{phase}.grad_accum",
            )  # fmt: skip
        asks.append(Ask(f"finetune phase {phase}", "workers", workers, per, key, batch))
    return asks


def stage_asks(cfg: dict, stages: list[tuple[str, str]]) -> list[Ask]:
    """Every ask of the job's stages, given as (name, kind): kind `train`, `actors` or `tasks`."""
    asks: list[Ask] = []
    for name, kind in stages:
        s = cfg.get(name) or {}
        per = {"CPU": _number(s.get("num_cpus"), 1), "GPU": _number(s.get("num_gpus"), 0)}
        if kind == "train":
            asks += train_asks(cfg, name)
        elif kind == "actors":
            asks.append(Ask(name, "actors", int(s.get("num_actors", 1)), per, f"{name}.num_actors"))
        elif kind == "tasks":
            asks.append(Ask(name, "task", 1, per, f"{name}.num_cpus"))
    return asks


def max_resources_problems(value: Any) -> list[str]:
    """`ray.max_resources`: null, or a mapping of resource name (CPU, GPU, …) to a number >= 0."""
    if value is None:
        return []
    if not isinstance(value, dict) or not value:
        return [f"ray.max_resources={value!r}: give null or a mapping such as {{GPU: 32, CPU: 512}}"]
    bad = [
        k
        for k, v in value.items()
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0
    ]
    if bad:
        return [f"ray.max_resources: {', '.join(map(str, bad))} must be a number >= 0 (e.g. ray.max_resources.GPU=32)"]
    return []


def capacity(live: dict[str, float], max_resources: dict | None) -> dict[str, float]:
    """What the cluster can hold: the live resources, each grown to the autoscaler's maximum."""
    have = {k: float(v) for k, v in live.items()}
    for k, v in (max_resources or {}).items():
        have[k] = max(have.get(k, 0.0), float(v))
    return have


def _amounts(resources: dict[str, float], names) -> str:
    return ", ".join(f"{resources.get(k, 0):g} {k}" for k in names)


def fit_count(per_unit: dict[str, float], have: dict[str, float]) -> int:
    """How many units of `per_unit` the resources `have` hold together."""
    counts = [math.floor(have.get(k, 0.0) / v + 1e-9) for k, v in per_unit.items() if v > 0]
    return min(counts) if counts else 1 << 30


def workers_keeping_batch(batch: Batch, asked: int, fit: int) -> tuple[int, int] | None:
    """The most workers (at most `fit`) that keep the global batch with the same micro-batch per
    worker, and the gradient accumulation that makes it up: (workers, grad_accum)."""
    micro = batch.micro(asked)
    for workers in range(fit, 0, -1):
        if micro and batch.global_batch % (workers * micro) == 0:
            return workers, batch.global_batch // (workers * micro)
    return None


def _train_remedy(ask: Ask, fit: int) -> str:
    batch = ask.batch
    if batch is None:
        return f"use {ask.count_key}={fit}"
    found = workers_keeping_batch(batch, ask.count, fit)
    micro = batch.micro(ask.count)
    if found is None:
        return f"no worker count up to {fit} divides the global batch {batch.global_batch} ({batch.key}.batch_size)"
    workers, accum = found
    how = (
        f"grad_accum {accum} follows from micro_batch {micro}"
        if batch.micro_batch is not None
        else f"with {batch.accum_key}={accum}"
    )
    keeps = f"{workers} × {accum} × {micro} = {batch.global_batch}, the same global batch"
    if workers == fit:
        return f"use {ask.count_key}={workers} ({how}; {keeps})"
    return (
        f"{ask.count_key}={fit} is refused because the global batch {batch.global_batch} "
        f"({batch.key}.batch_size, micro-batch {micro} per worker) is not divisible into {fit} workers — "
        f"use {ask.count_key}={workers} ({how}; {keeps})"
    )


def placement_problem(ask: Ask, have: dict[str, float], where: str) -> str | None:
    """Why `ask` cannot be placed on `have` (described as `where`), with what would work; None if it can."""
    short = [k for k, v in ask.total.items() if v > have.get(k, 0.0) + 1e-9]
    if not short:
        return None
    names = sorted(ask.total, key=lambda k: (k != "GPU", k))
    per = "{" + ", ".join(f"{k}: {ask.per_unit[k]:g}" for k in names) + "}"
    head = (
        f"{ask.stage}: {ask.count} {ask.unit} × {per} = {_amounts(ask.total, names)} cannot be placed; "
        f"the cluster has {_amounts(have, names)}{where}"
    )
    fit = fit_count(ask.per_unit, have)
    if fit == 0:
        one = "one worker" if ask.unit == "workers" else "one actor" if ask.unit == "actors" else "one task"
        return f"{head}. Not even {one} fits: lower its {', '.join(names)} or add nodes (or raise ray.max_resources)"
    if ask.unit == "workers":
        return f"{head}. At most {fit} workers fit: {_train_remedy(ask, fit)}"
    if ask.unit == "actors":
        return (
            f"{head}. {fit} actors fit: use {ask.count_key}={fit} (each actor takes an item when it is created, "
            "so an actor that never finds room would hold its item forever and the stage would never finish)"
        )
    return f"{head}: lower {ask.stage}.num_cpus / {ask.stage}.num_gpus"


def problems(asks: list[Ask], live: dict[str, float], max_resources: dict | None = None) -> list[str]:
    """One line per ask the cluster cannot place (empty: every ask fits)."""
    have = capacity(live, max_resources)
    where = ""
    if max_resources:
        names = sorted(have, key=lambda k: (k != "GPU", k))
        names = [k for k in names if k in ("CPU", "GPU") or k in max_resources]
        where = f" (live {_amounts(live, names)}; ray.max_resources up to {_amounts(have, names)})"
    found = [placement_problem(ask, have, where) for ask in asks]
    return [p for p in found if p]


def check(asks: list[Ask], live: dict[str, float], max_resources: dict | None = None) -> None:
    """Raise PipelineError (exit 2) naming every ask the cluster cannot place."""
    found = max_resources_problems(max_resources) or problems(asks, live, max_resources)
    if found:
        raise PipelineError(
            "the Ray cluster cannot hold what this config asks for (nothing was run; change what is named "
            "or add nodes, docs/cluster.md):\n  " + "\n  ".join(found)
        )
