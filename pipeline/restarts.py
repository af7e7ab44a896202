"""Ray Train restarts of a training phase, as the run record tells them.

With `…max_failures` > 0 (`FailureConfig`), Ray Train answers a dead worker (its process, or its
node) by starting a new worker group and running the train function again in the same driver;
the library loop then resumes from its own last checkpoint (`checkpoints/latest`), as a rerun
would. Each run of the train function is an *attempt*: rank 0 tells an `AttemptLog` actor (on the
driver's node, which lives as long as the driver) the step it resumed from, the world size, how
its global batch is spread (grad_accum, micro_batch), the node of every rank, and the last step it
logged. A phase with more than one attempt gets a run record (`runs/*.json` in its artifact) with
one entry per restart: the step it resumed from, the steps redone (at least: counted from the
attempt before's last logged step), the node(s) lost and the new world size. With an elastic range
(pipeline/elastic.py) the new size may differ: a shrink after a lost node that did not come back,
a grow once room returned; the entry says which, with the new accumulation and micro-batch.
"""

from __future__ import annotations

import logging
from typing import Any


class AttemptLog:
    """Ray actor body: the attempts of one fit, in the order they started."""

    def __init__(self) -> None:
        self.attempts: list[dict] = []

    def started(self, resumed_from: int, world_size: int, nodes: list[str], plan: dict | None = None) -> None:
        entry = {"resumed_from": resumed_from, "world_size": world_size, "nodes": nodes, "reached": None}
        self.attempts.append({**entry, **{k: v for k, v in (plan or {}).items() if k != "world_size"}})

    def reached(self, step: int) -> None:
        if self.attempts:
            self.attempts[-1]["reached"] = step

    def all(self) -> list[dict]:
        return self.attempts


def start_attempt_log() -> Any:
    """An `AttemptLog` actor pinned to the driver's node (a lost worker node must not take it along)."""
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    here = ray.get_runtime_context().get_node_id()
    return (
        ray.remote(AttemptLog)
        .options(num_cpus=0, max_restarts=0, scheduling_strategy=NodeAffinitySchedulingStrategy(here, soft=False))
        .remote()
    )


def report_attempt(log: Any, rank: int, world_size: int, resumed_from: int, plan: dict | None = None) -> None:
    """On every rank at the start of an attempt: rank 0 reports it with every rank's node (one
    all-gather; the process group is up before the train function runs) and how the global batch
    is spread this attempt (`plan`: grad_accum, micro_batch)."""
    import ray

    node = ray.get_runtime_context().get_node_id()
    nodes = [node]
    if world_size > 1:
        import torch.distributed as dist

        nodes = [None] * world_size
        dist.all_gather_object(nodes, node)
    if rank == 0:
        ray.get(log.started.remote(resumed_from, world_size, nodes, plan))


def restarts(attempts: list[dict]) -> list[dict]:
    """One entry per restart or resize: step resumed from, steps redone (at least), lost nodes,
    the world size before and after (`change`: restart at the same size, shrink or grow of an
    elastic range) and, where the attempt reported it, its grad_accum and micro_batch."""
    found = []
    for before, after in zip(attempts, attempts[1:]):
        reached = before["reached"] if before["reached"] is not None else after["resumed_from"]
        size, was = after["world_size"], before["world_size"]
        entry = {
            "step": after["resumed_from"],
            "steps_redone_at_least": max(0, reached - after["resumed_from"]),
            "lost_nodes": sorted(set(before["nodes"]) - set(after["nodes"])),
            "world_size": size,
            "world_size_before": was,
            "change": "restart" if size == was else "shrink" if size < was else "grow",
            "nodes": after["nodes"],
        }
        found.append(entry | {k: after[k] for k in ("grad_accum", "micro_batch") if k in after})
    return found


def record(stage: str, out, log: Any, started: float, runtime, failed: bool) -> None:
    """The run record of a fit that Ray Train restarted (nothing for a fit of one attempt)."""
    import time

    import ray

    from cache_schema import artifact as art

    try:
        attempts = ray.get(log.all.remote(), timeout=60)
        ray.kill(log)
    except Exception as exc:  # noqa: BLE001 — the record must not hide how the fit ended
        logging.getLogger(__name__).warning("%s: no record of its Ray Train attempts (%s)", stage, exc)
        return
    if len(attempts) < 2:
        return
    art.write_run_record(
        out,
        {
            "stage": stage,
            "started": started,
            "seconds": time.time() - started,
            "failed": failed,
            "attempts": attempts,
            "restarts": restarts(attempts),
            "nodes": runtime.nodes(),  # every node the run saw, and which it lost
        },
    )
