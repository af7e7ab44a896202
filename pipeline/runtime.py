"""The Ray runtime: start or join Ray, run a stage's work items on tasks or on an actor pool.

Work functions are named by dotted path (`"stages.decode:decode_item"`) and imported inside
the worker, so nothing but small plain payloads travels through Ray. Each returns a small
manifest dict; the wrapper adds where and how long it ran. A deterministic failure is caught
in the worker and comes back as a manifest with `ok: False`. A worker that dies is judged by
why (`failure_kind`): an item whose node was lost is resubmitted (up to `ray.max_retries`
times: that is transient), one killed by Ray's memory monitor once (`ray.oom_retries`), and
one whose process crashed on a node that stayed up (a segfault in native code: deterministic
for that input) is not retried unless `ray.crash_retries` asks; each is reported for what it
was. The driver resubmits, not Ray, so that the reason is known before a retry is spent.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
import os
import signal
import socket
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from tqdm import tqdm

from pipeline import ray_job

log = logging.getLogger(__name__)


def resolve(path: str) -> Callable:
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


def _describe(exc: BaseException) -> str:
    """The error message a user needs; a short traceback only for unexpected exception types."""
    from cache_schema.storage import StorageError, named_error

    expected = {"SourceError", "ValueError", "ArtifactError", "TableError", "FileNotFoundError"}
    exc = named_error(exc) or exc  # a store's failure below zarr: named in one line, as the layer names it
    text = f"{type(exc).__name__}: {exc}"
    if type(exc).__name__ not in expected and not isinstance(exc, StorageError):
        text += "\n" + "".join(traceback.format_exception(exc)[-3:])
    return text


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


def _death_message(kind: str, exc: BaseException, attempts: int) -> str:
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


STORAGE_ENDPOINT_ENV = ("AWS_ENDPOINT_URL", "AWS_ENDPOINT_URL_S3", "AWS_ALLOW_HTTP", "AWS_REGION", "AWS_DEFAULT_REGION")
# What a node says about its own disk: its scratch folder and how much one staged input may take
# there. The driver's values name the driver's disk, so they are not sent to the workers of a
# joined cluster; `storage.scratch_dir` / `storage.stage_limit_gb` set one value for every node.
NODE_LOCAL_ENV = ("VIDIHAND_SCRATCH", "VIDIHAND_STAGE_LIMIT_GB")


def worker_env_vars(environ, worker_env: dict | None = None, configured: dict | None = None) -> dict[str, str]:
    """The variables a job's runtime env gives its Ray workers: the driver's `VIDIHAND_*` switches
    (fault injection) except the node-local ones, the object store's endpoint (never credentials:
    Ray keeps a job's runtime_env in its job table and dashboard), the run's own settings
    (`worker_env`: the config's storage keys), and `ray.runtime_env.env_vars` (`configured`) last."""
    forwarded = {k: v for k, v in environ.items() if k.startswith("VIDIHAND_") and k not in NODE_LOCAL_ENV}
    forwarded |= {k: environ[k] for k in STORAGE_ENDPOINT_ENV if environ.get(k)}
    return {**forwarded, **dict(worker_env or {}), **dict(configured or {})}


# A user's own `ray.runtime_env.worker_process_setup_hook` (a dotted name): `pin_ray_address` runs it
# after pinning, since a job has one hook.
CHAINED_SETUP_HOOK_ENV = "VIDIHAND_RAY_SETUP_HOOK"


def pin_ray_address() -> None:
    """Every worker of the job (the `worker_process_setup_hook`): RAY_ADDRESS names the cluster the
    worker belongs to.

    Ray's state API, asked without an address, connects to the *latest* Ray instance started on the
    machine. Ray Train's detached PlacementGroupCleaner asks it whether the run's controller is
    alive; where another instance with a dashboard started after ours (a colleague's `ray start`, a
    second job on a shared node, another test) it finds no such actor there, takes the controller
    for dead and removes the run's placement group, killing the training workers mid-phase.
    """
    import ray

    os.environ["RAY_ADDRESS"] = ray.get_runtime_context().gcs_address
    chained = os.environ.get(CHAINED_SETUP_HOOK_ENV)
    if chained:
        module, _, name = chained.rpartition(".")
        getattr(importlib.import_module(module), name)()


def job_runtime_env(configured: dict | None, forwarded: dict[str, str]) -> dict:
    """The job's runtime env: the configured one, the forwarded variables, and `pin_ray_address` as
    its setup hook (a configured hook, given by dotted name, runs after it)."""
    runtime_env = dict(configured or {})
    env_vars = dict(forwarded)
    user_hook = runtime_env.pop("worker_process_setup_hook", None)
    if user_hook:
        if not isinstance(user_hook, str):
            raise ValueError("ray.runtime_env.worker_process_setup_hook: give a dotted name, e.g. mypkg.setup")
        env_vars[CHAINED_SETUP_HOOK_ENV] = user_hook
    if env_vars:
        runtime_env["env_vars"] = env_vars
    runtime_env["worker_process_setup_hook"] = f"{__name__}.pin_ray_address"
    return runtime_env


class _SigintFlag:
    """Set by Ctrl-C while `_deferred_sigint` is active; `check()` raises it at a safe point."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.handler = None  # ours, while installed (main thread only)

    def check(self) -> None:
        if self.event.is_set():
            raise KeyboardInterrupt

    def reclaim(self) -> None:
        """Put our handler back if code run meanwhile replaced it (the next Ctrl-C is ours again)."""
        if self.handler is not None and signal.getsignal(signal.SIGINT) is not self.handler:
            signal.signal(signal.SIGINT, self.handler)


@contextlib.contextmanager
def _deferred_sigint():
    """Turn SIGINT into a flag for the duration (main thread only; elsewhere a no-op flag).

    Leaving the block with the flag set and no other exception raises KeyboardInterrupt, so a
    Ctrl-C that arrived during the last statement is never lost.
    """
    flag = _SigintFlag()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return
    flag.handler = lambda signum, frame: flag.event.set()
    previous = signal.signal(signal.SIGINT, flag.handler)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, previous)
    flag.check()


class _Retries:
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


def run_item(fn_path: str, payload: dict, context: Any = None) -> dict:
    """Run one work item here; never raises for the item's own (deterministic) errors."""
    import ray  # local: this module is also imported where Ray is not initialised

    started = time.time()
    manifest = {"item": payload["item_id"], "ok": True, "error": None}
    try:
        fn = resolve(fn_path)
        result = fn(payload) if context is None else fn(context, payload)
        manifest.update(result or {})
    except Exception as exc:  # noqa: BLE001 — the item's failure is data, not a crash
        manifest.update(ok=False, error=_describe(exc))
    try:
        node = ray.get_runtime_context().get_node_id()
    except Exception:
        node = None
    manifest.update(seconds=time.time() - started, host=socket.gethostname(), pid=os.getpid(), node_id=node)
    return manifest


class _Worker:
    """Actor body for model-holding stages: builds its context (the model) once."""

    def __init__(self, setup_path: str, setup_payload: dict):
        self.context = resolve(setup_path)(setup_payload)

    def run(self, fn_path: str, payload: dict) -> dict:
        return run_item(fn_path, payload, self.context)


class Runtime:
    """Owns the Ray connection for one CLI invocation."""

    def __init__(self, ray_cfg: dict, worker_env: dict | None = None):
        self.cfg = dict(ray_cfg)
        self.worker_env = dict(worker_env or {})  # set for every worker of the job (`worker_env_vars`)
        self._started = False

    def start(self) -> None:
        """Join the cluster `address` names (`ray=cluster`, `ray.address=...`), or the Ray job's
        this driver is the entrypoint of, or else start a private local instance; never join a Ray
        that happens to run on this machine."""
        import ray

        if self._started or ray.is_initialized():
            self._started = True
            return
        address = self.cfg.get("address") or None
        kwargs: dict[str, Any] = dict(
            include_dashboard=False,
            log_to_driver=bool(self.cfg.get("log_to_driver", True)),
            configure_logging=True,
            logging_level=logging.WARNING,
        )
        configured = dict(self.cfg.get("runtime_env") or {})
        # Fault-injection switches, the endpoint and the run's storage settings travel to workers
        # even on a cluster that was started before this driver (whose workers do not inherit the
        # driver's environment); credentials do not: each node reads its own, from the standard places.
        forwarded = worker_env_vars(os.environ, self.worker_env, configured.get("env_vars"))
        # Inside a Ray job (`ray job submit`, a RayJob) no address means the job's cluster, and the
        # job's own runtime env holds: only what it does not set is added (pipeline/ray_job.py).
        address, kwargs["runtime_env"] = ray_job.connection(address, job_runtime_env(configured, forwarded))
        if address:
            ray.init(address=address, **kwargs)
        else:
            if self.cfg.get("num_cpus") is not None:
                kwargs["num_cpus"] = int(self.cfg["num_cpus"])
            if self.cfg.get("num_gpus") is not None:
                kwargs["num_gpus"] = int(self.cfg["num_gpus"])
            if self.cfg.get("object_store_memory"):
                kwargs["object_store_memory"] = int(self.cfg["object_store_memory"])
            # "local" always starts a private instance: ray.init() with no address would join any Ray
            # already running on this machine (RAY_ADDRESS, or the last `ray start`), someone
            # else's included, whose workers would run our items and whose results we unpickle.
            ray.init(address="local", **kwargs)
        self._started = True

    def nodes(self) -> list[dict]:
        """The cluster's nodes as Ray sees them now (for run records: which nodes a run saw, lost)."""
        import ray

        if not ray.is_initialized():
            return []
        return [
            {"node_id": n["NodeID"], "address": n.get("NodeManagerAddress"), "alive": bool(n["Alive"])}
            for n in ray.nodes()
        ]

    def shutdown(self) -> None:
        import ray

        if self._started and ray.is_initialized():
            ray.shutdown()
        self._started = False

    # ----------------------------------------------------------------- tasks

    def map_tasks(
        self,
        desc: str,
        fn_path: str,
        payloads: Sequence[dict],
        num_cpus: float = 1,
        num_gpus: float = 0,
        max_retries: int | None = None,
        progress: Progress | None = None,
    ) -> list[dict]:
        """One Ray task per payload; returns manifests in completion order. `progress`: see `_drain`."""
        import ray

        self.start()
        # Ray retries nothing itself: _drain resubmits by the reason a worker died.
        remote = ray.remote(run_item).options(num_cpus=num_cpus, num_gpus=num_gpus, max_retries=0)
        by_id = {p["item_id"]: p for p in payloads}
        pending = {remote.remote(fn_path, p): p["item_id"] for p in payloads}

        def resubmit(ref, item_id: str) -> None:
            pending[remote.remote(fn_path, by_id[item_id])] = item_id

        return self._drain(desc, pending, len(payloads), _Retries(self.cfg, max_retries), resubmit, progress=progress)

    # ----------------------------------------------------------------- actors

    def map_actors(
        self,
        desc: str,
        setup_path: str,
        setup_payload: dict,
        fn_path: str,
        payloads: Sequence[dict],
        num_actors: int,
        num_cpus: float = 1,
        num_gpus: float = 0,
        progress: Progress | None = None,
    ) -> list[dict]:
        """A pool of `num_actors` actors, each built once, fed items as they free up. `progress`: see `_drain`."""
        import ray

        self.start()
        # Ray restarts nothing itself: an actor that dies is dropped, its item resubmitted or
        # reported by _drain according to why it died, and a replacement started; the
        # replacement takes work only once it is up (a probe), so that no item waits on an actor
        # the cluster has no room for while the survivors drain the queue.
        actor_cls = ray.remote(_Worker).options(num_cpus=num_cpus, num_gpus=num_gpus, max_restarts=0)
        count = max(1, min(num_actors, len(payloads)))
        actors = [actor_cls.remote(setup_path, setup_payload) for _ in range(count)]
        by_id = {p["item_id"]: p for p in payloads}
        queue = list(payloads)
        pending: dict = {}
        owner: dict = {}
        probes: dict = {}
        idle: list = []  # live actors with nothing to do (the queue was empty when they finished)
        last_death = {"error": "no worker could be started"}

        def feed(actor) -> None:
            if not queue:
                idle.append(actor)
                return
            payload = queue.pop(0)
            ref = actor.run.remote(fn_path, payload)
            pending[ref] = payload["item_id"]
            owner[ref] = actor

        def abandoned() -> list[dict]:
            """Fail the queue when no actor is left or coming: nothing would ever run it."""
            if actors or probes or not queue:
                return []
            failed = [
                {"item": p["item_id"], "ok": False, "error": f"not run: every worker died ({last_death['error']})"}
                for p in queue
            ]
            queue.clear()
            return failed

        def on_probe(ref) -> list[dict]:
            actor = probes.pop(ref)
            try:
                ray.get(ref)
            except Exception as exc:  # noqa: BLE001 — the replacement could not start either
                log.warning("%s: a replacement worker could not start (%s)", desc, type(exc).__name__)
                return abandoned()
            actors.append(actor)
            feed(actor)
            return []

        def on_done(ref, died: bool, manifest: dict | None = None) -> list[dict]:
            actor = owner.pop(ref)
            if not died:
                feed(actor)
                return []
            actors.remove(actor)
            if manifest is not None:
                last_death["error"] = manifest.get("error", "")
            if manifest is None or manifest.get("death") != "setup":  # a setup failure would only repeat
                fresh = actor_cls.remote(setup_path, setup_payload)
                probes[fresh.__ray_ready__.remote()] = fresh
            return abandoned()

        def resubmit(ref, item_id: str) -> None:
            queue.insert(0, by_id[item_id])  # first in line for the next free actor
            on_done(ref, True)
            if idle and queue:  # a survivor that already ran out of work takes it now: the
                feed(idle.pop(0))  # replacement may never find room while the survivors live

        for actor in actors:
            feed(actor)
        try:
            return self._drain(
                desc, pending, len(payloads), _Retries(self.cfg), resubmit, on_done, probes, on_probe, progress
            )
        finally:
            for actor in actors + list(probes.values()):
                ray.kill(actor)

    # ----------------------------------------------------------------- Ray Train

    def fit(
        self,
        loop_fn: Callable[[dict], None],
        loop_config: dict,
        num_workers: int,
        use_gpu: bool,
        resources_per_worker: dict[str, float],
        storage_path: str,
        max_failures: int = 0,
    ) -> Any:
        """Run `loop_fn(loop_config)` on `num_workers` Ray Train workers (TorchTrainer: one torch
        process group, gloo on CPUs, NCCL on GPUs); Ray Train keeps its own records under
        `storage_path/train`. A worker that dies or raises restarts the worker group, `loop_fn`
        again, up to `max_failures` times (pipeline/restarts.py); after that it raises. Returns
        Ray Train's result.
        """
        # Ctrl-C only sets a flag while this runs, and KeyboardInterrupt is raised here, between
        # Python statements. A KeyboardInterrupt raised by the default handler inside a C++
        # extension's initialiser (importing ray.train.torch initialises torch.distributed's
        # pybind module) escapes as a C++ exception and aborts the process (SIGABRT, seen in CI).
        with _deferred_sigint() as interrupted:
            from ray.train import FailureConfig, RunConfig, ScalingConfig
            from ray.train.torch import TorchTrainer

            interrupted.check()
            self.start()
            interrupted.check()
            trainer = TorchTrainer(
                loop_fn,
                train_loop_config=loop_config,
                scaling_config=ScalingConfig(
                    num_workers=num_workers, use_gpu=use_gpu, resources_per_worker=dict(resources_per_worker)
                ),
                run_config=RunConfig(
                    storage_path=str(storage_path),
                    name="train",
                    failure_config=FailureConfig(max_failures=int(max_failures)),
                ),
            )
            # fit() runs in a thread of its own: on the main thread Ray Train replaces the SIGINT
            # handler with a "graceful abort" that ignores Ctrl-C while its workers start (and then
            # exits 0). Here Ctrl-C raises KeyboardInterrupt in this thread at once (the CLI exits
            # 130); the training workers end with this driver, the last checkpoint stays on disk.
            outcome: dict[str, Any] = {}

            def fit() -> None:
                try:
                    outcome["result"] = trainer.fit()
                except BaseException as exc:  # noqa: BLE001 — handed to the caller's thread below
                    outcome["error"] = exc

            interrupted.check()
            thread = threading.Thread(target=fit, name="ray-train-fit", daemon=True)
            thread.start()
            while thread.is_alive():
                interrupted.check()
                interrupted.reclaim()
                thread.join(timeout=0.2)
        if "error" in outcome:
            raise outcome["error"]
        return outcome["result"]

    # ----------------------------------------------------------------- progress

    def _drain(
        self,
        desc: str,
        pending: dict,
        total: int,
        retries: _Retries,
        resubmit: Callable[[Any, str], None],
        on_done: Callable[..., list[dict]] | None = None,
        probes: dict | None = None,
        on_probe: Callable[[Any], list[dict]] | None = None,
        progress: Progress | None = None,
    ) -> list[dict]:
        """Wait until every item has its manifest, with one progress bar (done/total, rate, ETA).

        A ref whose worker died is resubmitted when `retries` allows its kind of death, else
        reported as a failed manifest that says what happened (`_death_message`). `probes` are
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
                            "error": _death_message(kind, exc, retries.deaths(item_id)),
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
    """What `Runtime._drain` counts instead of items: `total` units, `poll()` → units finished so far."""

    total: int
    unit: str

    def poll(self) -> int: ...
