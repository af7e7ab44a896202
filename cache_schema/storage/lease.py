"""The writer lock of an artifact on an object store (and in memory): a lease, built on `Storage`.

An object store has no `flock` and no process ids of other machines, so one writer per artifact
is kept by the store's two conditional writes alone:

- **take**: `create` the lease object (`<artifact>/.lock`, If-None-Match): of several runs
  exactly one creates it;
- **renew**: every `heartbeat_s` the holder rewrites it with a compare-and-swap on the ETag it
  last wrote (If-Match); the body carries a counter and the time, so every renewal is new bytes
  and a new ETag;
- **take over**: a lease whose object has not changed for `stale_after_s` (its last-modified
  time, the store's clock, against ours: clocks are assumed within a few seconds of each other,
  as NTP keeps them), or whose holder is a dead process on this host, is replaced with a
  compare-and-swap on the ETag the taker read. Of two takers of one stale lease exactly one
  swap succeeds: the other finds another ETag and is refused naming the winner;
- **lose**: a renewal that fails its compare-and-swap means another run took the lease over;
  the holder marks itself lost (`lost` is set, `ensure_held` raises `LeaseLost`) and its stage
  stops writing at the next item boundary;
- **release**: the holder deletes the lease when it still names its token.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time

from .base import Stamp, Storage, join_key
from .errors import LeaseHeld, LeaseLost, MissingObject, ObjectExists, VersionMismatch

log = logging.getLogger(__name__)

LEASE_KEY = ".lock"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


class Lease:
    """One writer of the artifact at `prefix` of `storage` (see the module doc)."""

    def __init__(
        self,
        storage: Storage,
        prefix: str = "",
        heartbeat_s: float = 10.0,
        stale_after_s: float = 120.0,
        clock=time.time,
    ):
        if stale_after_s < 3 * heartbeat_s:
            raise ValueError(
                f"lock_stale_after_s={stale_after_s:g} is below three heartbeats ({3 * heartbeat_s:g} s): a live "
                f"writer would lose its lease; use lock_stale_after_s={3 * heartbeat_s:g} or more"
            )
        self.storage, self.key = storage, join_key(prefix, LEASE_KEY)
        self.path = storage.describe(self.key)  # for messages, as a file lock names its file
        self.heartbeat_s, self.stale_after_s = heartbeat_s, stale_after_s
        self.clock = clock
        self.token = f"{socket.gethostname()}-{os.getpid()}-{time.time_ns()}-{threading.get_ident()}"
        self.stamp: Stamp | None = None
        self.renewals = 0
        self.lost = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._write = threading.Lock()  # a renewal and the release never interleave

    # ----------------------------------------------------------------- the body

    def _body(self) -> bytes:
        return json.dumps(
            {
                "host": socket.gethostname(),
                "pid": os.getpid(),
                "token": self.token,
                "started": time.strftime("%Y-%m-%d %H:%M:%S"),
                "renewed_unix": self.clock(),
                "renewals": self.renewals,
            },
            sort_keys=True,
        ).encode()

    def holder(self) -> dict | None:
        """The lease's holder as recorded ({} when unreadable), or None when there is no lease."""
        return self.read_holder()[0]

    def read_holder(self) -> tuple[dict | None, Stamp | None, float | None]:
        """(body, stamp, age in seconds) of the lease now in place; (None, None, None) when absent.
        An unreadable body is returned as {} (damage: a lease is always written whole)."""
        try:
            raw, stamp = self.storage.read_stamped(self.key)
        except MissingObject:
            return None, None, None
        try:
            body = json.loads(raw)
            body = body if isinstance(body, dict) else {}
        except ValueError:
            body = {}
        return body, stamp, self._age(body)

    def _age(self, body: dict) -> float:
        """Seconds since the holder last renewed, by the later of its own stamp and the store's."""
        renewed = body.get("renewed_unix")
        modified = self.storage.modified(self.key)
        times = [t for t in (renewed if isinstance(renewed, (int, float)) else None, modified) if t is not None]
        return self.clock() - max(times) if times else float("inf")

    def _is_stale(self, body: dict, age: float) -> bool:
        if not body:
            return True
        pid = body.get("pid")
        if body.get("host") == socket.gethostname() and isinstance(pid, int) and pid > 0 and pid != os.getpid():
            if not _pid_alive(pid):
                return True  # its process is gone: no need to wait out the heartbeat
        return age > self.stale_after_s

    # ----------------------------------------------------------------- take, renew, release

    def acquire(self) -> Lease:
        try:
            self.stamp = self.storage.create(self.key, self._body())
        except ObjectExists:
            body, stamp, age = self.read_holder()
            if stamp is None:  # released between our create and our read: try once more
                return self.acquire()
            if not self._is_stale(body, age):
                raise LeaseHeld(self._held_message(body, age)) from None
            log.warning("taking over the stale lease %s (holder %s)", self.storage.describe(self.key), body)
            try:
                self.stamp = self.storage.swap(self.key, self._body(), stamp)
            except (VersionMismatch, MissingObject):
                now, _, age = self.read_holder()
                raise LeaseHeld(self._held_message(now or {}, age or 0.0, took_over=True)) from None
        self._thread = threading.Thread(target=self._beat, daemon=True, name=f"lease {self.key}")
        self._thread.start()
        return self

    def _held_message(self, body: dict, age: float, took_over: bool = False) -> str:
        how = "took this stale lease over first" if took_over else "is writing this artifact"
        return (
            f"{self.storage.describe(self.key)}: another run {how} (host {body.get('host')}, pid "
            f"{body.get('pid')}, started {body.get('started')}, last heartbeat {age:.0f} s ago). Wait for it; "
            f"a lease without a heartbeat for lock_stale_after_s={self.stale_after_s:g} s is taken over"
        )

    def renew(self) -> bool:
        """One heartbeat: a compare-and-swap on our last ETag. False (and `lost` set) when another
        run has taken the lease."""
        with self._write:
            if self.lost.is_set() or self.stamp is None:
                return False
            self.renewals += 1
            try:
                self.stamp = self.storage.swap(self.key, self._body(), self.stamp)
                return True
            except (VersionMismatch, MissingObject):
                self.lost.set()
                body, _, _ = self.read_holder()
                log.error(
                    "%s: this run lost its lease (holder now %s); it stops writing",
                    self.storage.describe(self.key),
                    body,
                )
                return False

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat_s):
            try:
                if not self.renew():
                    return
            except Exception as exc:  # the store unreachable for one beat: try again at the next
                log.warning("%s: lease renewal failed (%s); retrying", self.storage.describe(self.key), exc)

    def ensure_held(self) -> None:
        if self.lost.is_set():
            raise LeaseLost(
                f"{self.storage.describe(self.key)}: another run took this artifact's lease over; this run "
                "stopped writing (what it had completed stays recorded)"
            )

    def release(self) -> None:
        self._stop.set()
        with self._write:
            if self.lost.is_set() or self.stamp is None:
                return
            body, stamp, _ = self.read_holder()
            if body is not None and body.get("token") == self.token:
                self.storage.delete(self.key)
            self.stamp = None

    def __enter__(self) -> Lease:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
