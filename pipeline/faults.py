"""Fault injection for tests: callbacks that make a process die as kill -9 would, at a chosen point.

Tests switch a fault on with a hidden config key passed as a Hydra override, e.g.
`+faults.crash_at_step=3` (read by pipeline/trained.py); the library loops only ever see the
callback they are handed, never a variable they read themselves.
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
