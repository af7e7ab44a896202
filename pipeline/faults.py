"""Fault injection for tests: callbacks that make a process die as kill -9 would, at a chosen point.

Tests switch a fault on with a hidden config key passed as a Hydra override:
`+faults.crash_at_step=3` (read by pipeline/trained.py: the training loops get the callback;
`+faults.stall_at_step=3` stalls there instead, for a lost-node test) or
`+faults.crash_after_data=ITEM` (carried in every work payload: the item whose id contains ITEM
dies between its data and its completion record, pipeline/stage.py: record_done), or
`+faults.stall_on_node=NODE_ID` (every item on that Ray node stops there, as if hung, until the
node is taken away: a lost-node test's way to have items in flight on the node it removes).
In a sweep, `+faults.sweep_jobs=[N,...]` gives the fault switches to those jobs only (by job
number; pipeline/sweep/launch.py strips them from the others). `crash_item` is a work function that
dies like a segfault. The library only ever sees the
callback it is handed, never a variable it reads itself.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

KILLED = 137  # the exit status of a process killed by SIGKILL


def crash_at_step(step: int) -> Callable[[int], None]:
    """An `after_checkpoint` callback that ends the process right after the checkpoint of `step`
    (every rank calls it after the barrier): that checkpoint is kept, nothing after it."""
    step = int(step)

    def after_checkpoint(done: int) -> None:
        if done == step:
            os._exit(KILLED)

    return after_checkpoint


def stall_at_step(step: int, marker: str | None = None) -> Callable[[int], None]:
    """An `after_checkpoint` callback that stops every rank right after the checkpoint of `step`,
    as if hung, until its worker is taken away (`faults.stall_at_step`, with `faults.stall_marker`
    written first): a lost-node test's moment to remove a node with training in flight. A Ray
    Train restart resumes after that checkpoint, so it never stalls again."""
    step = int(step)

    def after_checkpoint(done: int) -> None:
        if done == step:
            if marker:
                Path(marker).parent.mkdir(parents=True, exist_ok=True)
                Path(marker).write_text(str(done))
            time.sleep(3600)

    return after_checkpoint


def crash_before_record(faults: dict | None, item_id: str) -> None:
    """End the process if `faults.crash_after_data` names (part of) this item's id: its data is on
    disk, its completion record is not, as a kill -9 at that moment would leave it."""
    target = (faults or {}).get("crash_after_data")
    if target and str(target) in item_id:
        os._exit(KILLED)
    stall_on = (faults or {}).get("stall_on_node")
    if stall_on:
        import ray

        if ray.is_initialized() and ray.get_runtime_context().get_node_id() == str(stall_on):
            marker = Path(str((faults or {}).get("stall_marker") or os.devnull))
            if marker != Path(os.devnull):
                marker.parent.mkdir(parents=True, exist_ok=True)
                marker.write_text(item_id)
            time.sleep(3600)  # until the node goes away


def crash_item(*args) -> dict:
    """A work function (task: `(payload)`, actor: `(context, payload)`) whose process dies as a
    segfault would, after counting its attempt in `payload["attempts_file"]`; with
    `payload["crash"]` false it returns its pid instead."""
    payload = args[-1]
    with open(payload["attempts_file"], "a") as fh:
        fh.write(f"{payload['item_id']} {os.getpid()}\n")
    if payload.get("crash", True):
        os._exit(139)
    return {"pid": os.getpid()}
