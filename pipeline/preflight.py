"""The job's checks against the Ray cluster itself, after its config and inputs are checked and
before any stage runs (called from `pipeline/stage.py: check_config`): what the stages ask for
against what the cluster holds (pipeline/resources.py), and, on a cluster of several nodes, that
every node sees the run tree and the inputs (pipeline/shared_root.py).

A private local instance (`ray.address` unset) is one node: its resources are what `ray.num_cpus`
/ `ray.num_gpus` declare (else the machine's CPUs), so the laptop case costs no Ray start unless
an ask exceeds them. A cluster is joined for the check through the job's own runtime (which the
stages then use); a cluster that does not answer is left for the first stage to report, as before
this check.
"""

from __future__ import annotations

import logging
import os
import sys

from pipeline import resources, shared_root

log = logging.getLogger("pipeline")


def _kind(stage) -> str:
    if stage.name in resources.TRAIN_STAGES:
        return "train"
    if getattr(stage, "actor_setup", ""):
        return "actors"
    return "tasks" if getattr(stage, "work_fn", "") else ""


def declared_local(ray_cfg: dict) -> dict[str, float]:
    """What a private local instance will hold, as far as known without starting it: the declared
    CPUs (else the machine's) and the declared GPUs (unknown, so absent, when not declared)."""
    have = {"CPU": float(ray_cfg["num_cpus"] if ray_cfg.get("num_cpus") is not None else os.cpu_count() or 1)}
    if ray_cfg.get("num_gpus") is not None:
        have["GPU"] = float(ray_cfg["num_gpus"])
    return have


def _decided_locally(asks: list[resources.Ask], have: dict[str, float]) -> bool:
    """True when every ask fits what is known of a local instance (nothing to refuse)."""
    known = all(k in have for a in asks for k in a.total)
    return known and not resources.problems(asks, have)


def check_cluster(stages, ctx, runtime) -> None:
    """Refuse (PipelineError, exit 2) a job whose stages the cluster cannot place, or whose files
    some node does not see; see the module docstring for what is checked where. `runtime` is the
    job's own (pipeline/runtime.py `Runtime`): joined here, it stays up for the stages."""
    cfg = ctx.cfg
    ray_cfg = dict(cfg.get("ray") or {})
    asks = resources.stage_asks(cfg, [(s.name, _kind(s)) for s in stages])
    max_resources = ray_cfg.get("max_resources")
    resources.check([], {}, max_resources)  # a malformed ray.max_resources, before anything is joined
    ray_module = sys.modules.get("ray")
    joined = bool(ray_cfg.get("address")) or (ray_module is not None and ray_module.is_initialized())
    if not joined and _decided_locally(asks, resources.capacity(declared_local(ray_cfg), max_resources)):
        return  # one local node (no shared-root check) and every ask fits it: no Ray start
    try:
        runtime.start()
    except Exception as exc:  # noqa: BLE001 — no cluster answers: the first stage reports it, as always
        log.warning("the Ray cluster could not be checked before the run (%s: %s)", type(exc).__name__, exc)
        return
    import ray

    resources.check(asks, ray.cluster_resources(), max_resources)
    nodes = shared_root.alive_nodes()
    if len(nodes) > 1:
        shared_root.check(cfg, [s.name for s in stages], nodes, shared_root.ray_reader())
