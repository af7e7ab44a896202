"""One run's context: its plain config, its run tree, and what is worked out once per run.

`status`, `check_upstream`, `run` and `validate` all need a stage's plan (and the identities of
the models behind it, which can take seconds to hash); the context computes each once and
forgets everything as soon as a stage has written, because plans read upstream artifacts.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from typing import Any, TypeVar

from cache_schema.layout import RunLayout
from pipeline.errors import PipelineError

T = TypeVar("T")

_TRUE = {"true", "yes", "on", "1"}
_FALSE = {"false", "no", "off", "0", ""}


def parse_bool(key: str, value: Any) -> bool:
    """A yes/no setting, parsed strictly: true/false, yes/no, on/off, 1/0 (any case); else PipelineError."""
    if isinstance(value, bool):
        return value
    if value is None:
        return False
    if isinstance(value, int) and value in (0, 1):
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in _TRUE | _FALSE:
        return value.strip().lower() in _TRUE

    raise PipelineError(f"{key}={value!r} is not a yes/no value; use {key}=true or {key}=false")


class RunContext:
    """What one CLI job (or one call from Python) works with."""

    def __init__(self, cfg: dict[str, Any]):
        self.cfg = cfg
        self._memo: dict[Hashable, Any] = {}

    @property
    def layout(self) -> RunLayout:
        return RunLayout.of(self.cfg)

    @property
    def force(self) -> bool:
        return parse_bool("force", self.cfg.get("force", False))

    @property
    def lock_stale_after_s(self) -> float:
        return float(self.cfg.get("lock_stale_after_s", 120))

    def once(self, key: Hashable, compute: Callable[[], T]) -> T:
        """`compute()` the first time `key` is asked for in this run (until `forget`)."""
        if key not in self._memo:
            self._memo[key] = compute()
        return self._memo[key]

    def forget(self) -> None:
        """Drop every remembered plan and identity: an artifact has changed."""
        self._memo.clear()
