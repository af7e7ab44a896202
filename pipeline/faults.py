"""Fault injection for tests: callbacks that make a process die as kill -9 would, at a chosen point.

Tests switch a fault on with a hidden config key passed as a Hydra override:
`+faults.crash_at_step=3` (read by pipeline/trained.py: the training loops get the callback) or
`+faults.crash_after_data=ITEM` (carried in every work payload: the item whose id contains ITEM
dies between its data and its completion record, pipeline/stage.py: record_done). The library
only ever sees the callback it is handed, never a variable it reads itself.
"""

from __future__ import annotations

import os
from collections.abc import Callable

KILLED = 137  # the exit status of a process killed by SIGKILL


def crash_at_step(step: int) -> Callable[[int], None]:
    """An `after_checkpoint` callback that ends the process right after the checkpoint of `step`
    (every rank calls it after the barrier): that checkpoint is kept, nothing after it."""
    step = int(step)

    def after_checkpoint(done: int) -> None:
        if done == step:
            os._exit(KILLED)

    return after_checkpoint


def crash_before_record(faults: dict | None, item_id: str) -> None:
    """End the process if `faults.crash_after_data` names (part of) this item's id: its data is on
    disk, its completion record is not, as a kill -9 at that moment would leave it."""
    target = (faults or {}).get("crash_after_data")
    if target and str(target) in item_id:
        os._exit(KILLED)
