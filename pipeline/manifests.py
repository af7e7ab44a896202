"""Waiting for a stage's work items: every item's manifest, with one progress bar.

A worker that dies is judged by why (`failure_kind`): an item whose node was lost is resubmitted
(up to `ray.max_retries` times: that is transient), one killed by Ray's memory monitor once
(`ray.oom_retries`), and one whose process crashed on a node that stayed up (a segfault in native
code: deterministic for that input) is not retried unless `ray.crash_retries` asks; each is
reported for what it was (`death_message`). The driver resubmits, not Ray, so that the reason is
known before a retry is spent. Tasks (`Runtime.map_tasks`) and actor pools (`ActorPool`) share it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any, Protocol

from tqdm import tqdm

log = logging.getLogger("pipeline.runtime")  # the runtime's warnings keep one logger name


def failure_kind(exc: BaseException) -> str:
    """Why a worker died while running an item: "node" (its node was lost: transient), "oom"
    (killed by Ray's memory monitor), "runtime_env" (Ray could not set up the job's runtime env
    for it), "setup" (an actor's model could not be built) or "crash" (its process died on a live
    node)."""
    from ray import exceptions as rx

    if isinstance(exc, rx.RuntimeEnvSetupError):
        return "runtime_env"
    if isinstance(exc, (rx.NodeDiedError, rx.LocalRayletDiedError)):
        return "node"
    if isinstance(exc, rx.OutOfMemoryError):
        return "oom"
    if isinstance(exc, rx.ActorUnavailableError):
        return "node"
    if isinstance(exc, rx.RayActorError):
        if exc.actor_init_failed:
            return "setup"
        # Ray says which in words: "... because its worker process has died" (a crash) or
        # "... because its node has died" (ActorUnavailableError, above, while it is unreachable).
        text = str(exc).lower()
        if exc.preempted or "its node has died" in text or "node died" in text:
            return "node"
        return "crash"
    return "crash"


def death_message(kind: str, exc: BaseException, attempts: int) -> str:
    """What the run record says of an item whose worker died `attempts` times of `kind`."""
    first = str(exc).splitlines()[0] if str(exc) else ""
    cause = f"{type(exc).__name__}: {first}"
    tries = f"{attempts} attempt{'s' if attempts != 1 else ''}"
    if kind == "node":
        return f"worker died: its node was lost on each of {tries} ({cause}); transient, rerun to retry"
    if kind == "setup":
        return f"the worker could not be set up ({cause}); fix the cause and rerun"
    if kind == "runtime_env":
        # Ray's first line only says that it failed; its reason follows (a pip error, a missing
        # working_dir package, a setup hook that raised).
        reason = (getattr(exc, "error_message", None) or str(exc)).strip()
        return (
            f"Ray could not set up the runtime env of the worker ({type(exc).__name__}: {reason}); "
            "not retried: fix ray.runtime_env (or the job's runtime env) and rerun"
        )
    if kind == "oom":
        return (
            f"worker died: killed for memory on {tries} ({cause}); give the stage more memory per worker "
            "(fewer actors/tasks per node, or num_cpus per task) and rerun"
        )
    return (
        f"worker died: its process crashed on a node that stayed up, {tries} ({cause}). Not retried: a crash "
        "in native code is deterministic for this input, so rerunning fails the same way until the input or "
        "the code changes; the worker's log (python-core-worker-*.log in the Ray session folder) has the "
        "native trace. Rerun to retry (ray.crash_retries=N retries such crashes)"
    )


class Retries:
    """How many resubmissions each kind of worker death gets (`ray.max_retries` for lost nodes)."""

    def __init__(self, cfg: dict, max_retries: int | None = None):
        self.limits = {
            "node": int(cfg.get("max_retries", 3) if max_retries is None else max_retries),
            "oom": int(cfg.get("oom_retries", 1)),
            "crash": int(cfg.get("crash_retries", 0)),
            "setup": 0,
            "runtime_env": 0,
        }
        self.used: dict[tuple[str, str], int] = {}
        self.history: dict[str, list[dict]] = {}  # item -> its deaths (kind, error), for the run record

    def allow(self, item_id: str, kind: str, exc: BaseException) -> bool:
        """Count one death of `item_id`; True when it may be resubmitted."""
        first = str(exc).splitlines()[0] if str(exc) else ""
        self.history.setdefault(item_id, []).append({"kind": kind, "error": f"{type(exc).__name__}: {first}"})
        key = (item_id, kind)
        self.used[key] = self.used.get(key, 0) + 1
        return self.used[key] <= self.limits[kind]

    def deaths(self, item_id: str) -> int:
        return sum(n for (item, _), n in self.used.items() if item == item_id)


def collect(
    desc: str,
    pending: dict,
    total: int,
    retries: Retries,
    resubmit: Callable[[Any, str], None],
    on_done: Callable[..., list[dict]] | None = None,
    probes: dict | None = None,
    on_probe: Callable[[Any], list[dict]] | None = None,
    progress: Progress | None = None,
) -> list[dict]:
    """Wait until every item has its manifest, with one progress bar (done/total, rate, ETA).

    A ref whose worker died is resubmitted when `retries` allows its kind of death, else
    reported as a failed manifest that says what happened (`death_message`). `probes` are
    refs the caller waits on besides the items (actors coming up); `on_done` and `on_probe`
    return the manifests of items they had to give up.

    The bar counts items, or, with `progress`, the units it counts (e.g. video frames): polled
    here on the driver about once a second and after each finished item, so a stage whose
    items are long shows work finished inside them without any message from the workers.
    """
    import ray

    probes = probes if probes is not None else {}
    manifests: list[dict] = []
    if progress is None:
        bar = tqdm(total=total, desc=desc, unit="item", dynamic_ncols=True, mininterval=0.5)
    else:
        done = progress.poll()  # a resumed run's finished work: not part of the rate
        bar = tqdm(total=progress.total, initial=done, desc=desc, unit=progress.unit, dynamic_ncols=True)
        bar.set_postfix_str(f"0/{total} items", refresh=False)

    def add(found: list[dict]) -> None:
        manifests.extend(found)
        if progress is None:
            bar.update(len(found))
        elif found:
            bar.set_postfix_str(f"{len(manifests)}/{total} items", refresh=False)

    try:
        while len(manifests) < total and (pending or probes):
            ready, _ = ray.wait(list(pending) + list(probes), num_returns=1, timeout=1.0)
            for ref in ready:
                if ref in probes:
                    add(on_probe(ref))
                    continue
                item_id = pending.pop(ref)
                died = False
                try:
                    manifest = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 — the worker died; why decides what next
                    kind = failure_kind(exc)
                    if retries.allow(item_id, kind, exc):
                        log.warning("%s: %s: worker died (%s); resubmitting", desc, item_id, kind)
                        resubmit(ref, item_id)
                        continue
                    died = True
                    manifest = {
                        "item": item_id,
                        "ok": False,
                        "death": kind,
                        "error": death_message(kind, exc, retries.deaths(item_id)),
                    }
                attempts = retries.deaths(item_id) + (not died)  # every death was an attempt
                if attempts > 1:
                    manifest.update(attempts=attempts, deaths=retries.history[item_id])
                add([manifest])
                if on_done is not None:
                    add(on_done(ref, died, manifest))
            if progress is not None:
                bar.update(progress.poll() - bar.n)
    finally:
        bar.close()
    return manifests


class Progress(Protocol):
    """What `collect` counts instead of items: `total` units, `poll()` → units finished so far."""

    total: int
    unit: str

    def poll(self) -> int: ...
