"""The Ray runtime: start or join Ray, run a stage's work items on tasks or on an actor pool.

Work functions are named by dotted path (`"stages.decode:decode_item"`) and imported inside
the worker, so nothing but small plain payloads travels through Ray. Each returns a small
manifest dict; the wrapper adds where and how long it ran. A deterministic failure is caught
in the worker and comes back as a manifest with `ok: False`; a worker that dies is judged by
why it died (pipeline/manifests.py). Runs and sweeps start or join Ray here, the same way.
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
from dataclasses import dataclass
from typing import Any

from pipeline import ray_job
from pipeline.manifests import Progress, Retries, collect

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


# Ray Train's switch for its PreemptionWatcher actor (ray/train/v2/_internal/constants.py); see `Runtime.fit`.
PREEMPTION_WATCHER_ENV = "RAY_TRAIN_ENABLE_PREEMPTION_WATCHER"

# A private instance prestarts no idle workers for its first driver (Ray's
# `prestart_worker_first_driver`): every process this pipeline uses is an actor, a Ray Train worker
# or a task with the job's runtime env, and Ray starts those on demand; the prestarted ones mostly
# sat idle and were reaped, each having paid ~1 s of CPU importing Ray (measured on a 2-core machine:
# a train_decoder run's CPU steadier and ~20 % lower without them and the watcher above).
PRIVATE_RAY_SYSTEM_CONFIG = {"prestart_worker_first_driver": False}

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


@dataclass
class ClusterInfo:
    """Where the Ray cluster is and what it holds; empty until a runtime has started or joined one."""

    address: str = ""
    cpus: float = 0.0
    gpus: float = 0.0


class ActorPool:
    """`num_actors` actors (`_Worker`), each built once, fed one item at a time as they free up.

    Ray restarts nothing itself: an actor that dies is dropped, its item resubmitted or reported
    by `collect` according to why it died, and a replacement started; the replacement takes work
    only once it is up (a probe), so that no item waits on an actor the cluster has no room for
    while the survivors drain the queue.
    """

    def __init__(
        self,
        desc: str,
        setup_path: str,
        setup_payload: dict,
        fn_path: str,
        payloads: Sequence[dict],
        num_actors: int,
        num_cpus: float = 1,
        num_gpus: float = 0,
    ):
        import ray

        self.desc = desc
        self.setup = (setup_path, setup_payload)
        self.fn_path = fn_path
        self.total = len(payloads)
        self.actor_cls = ray.remote(_Worker).options(num_cpus=num_cpus, num_gpus=num_gpus, max_restarts=0)
        count = max(1, min(num_actors, len(payloads)))
        self.actors = [self.actor_cls.remote(*self.setup) for _ in range(count)]
        self.by_id = {p["item_id"]: p for p in payloads}
        self.queue = list(payloads)
        self.pending: dict = {}  # item ref -> item id
        self.owner: dict = {}  # item ref -> the actor running it
        self.probes: dict = {}  # readiness ref -> a replacement actor coming up
        self.idle: list = []  # live actors with nothing to do (the queue was empty when they finished)
        self.last_death = "no worker could be started"

    def submit(self, actor) -> None:
        """Give `actor` the next queued item, or keep it idle when the queue is empty."""
        if not self.queue:
            self.idle.append(actor)
            return
        payload = self.queue.pop(0)
        ref = actor.run.remote(self.fn_path, payload)
        self.pending[ref] = payload["item_id"]
        self.owner[ref] = actor

    def replace(self, actor, manifest: dict | None) -> None:
        """Drop a dead actor and start a replacement, unless it died building its model (a setup
        failure would only repeat)."""
        self.actors.remove(actor)
        if manifest is not None:
            self.last_death = manifest.get("error", "")
        if manifest is None or manifest.get("death") != "setup":
            fresh = self.actor_cls.remote(*self.setup)
            self.probes[fresh.__ray_ready__.remote()] = fresh

    def abandoned(self) -> list[dict]:
        """Fail the queue when no actor is left or coming: nothing would ever run it."""
        if self.actors or self.probes or not self.queue:
            return []
        failed = [
            {"item": p["item_id"], "ok": False, "error": f"not run: every worker died ({self.last_death})"}
            for p in self.queue
        ]
        self.queue.clear()
        return failed

    def admit(self, probe) -> list[dict]:
        """A replacement answered its probe: it joins the pool and takes an item (or could not start)."""
        import ray

        actor = self.probes.pop(probe)
        try:
            ray.get(probe)
        except Exception as exc:  # noqa: BLE001 — the replacement could not start either
            log.warning("%s: a replacement worker could not start (%s)", self.desc, type(exc).__name__)
            return self.abandoned()
        self.actors.append(actor)
        self.submit(actor)
        return []

    def finished(self, ref, died: bool, manifest: dict | None = None) -> list[dict]:
        """An item's ref settled: its actor takes the next item, or (dead) is replaced."""
        actor = self.owner.pop(ref)
        if not died:
            self.submit(actor)
            return []
        self.replace(actor, manifest)
        return self.abandoned()

    def resubmit(self, ref, item_id: str) -> None:
        """The item's actor died in a way that earns a retry: the item goes first in line."""
        self.queue.insert(0, self.by_id[item_id])  # first in line for the next free actor
        self.finished(ref, True)
        if self.idle and self.queue:  # a survivor that already ran out of work takes it now: the
            self.submit(self.idle.pop(0))  # replacement may never find room while the survivors live

    def drain(self, retries: Retries, progress: Progress | None = None) -> list[dict]:
        """Run every item; returns their manifests in completion order. Every actor is killed after."""
        import ray

        for actor in self.actors:
            self.submit(actor)
        try:
            return collect(
                self.desc,
                self.pending,
                self.total,
                retries,
                self.resubmit,
                self.finished,
                self.probes,
                self.admit,
                progress,
            )
        finally:
            for actor in self.actors + list(self.probes.values()):
                ray.kill(actor)


class Runtime:
    """Owns the Ray connection for one CLI invocation: a run's, or a sweep's whose jobs join it.

    A sweep's driver (`runs_work=False`) starts or joins the cluster the same way but runs no work
    of its own, so its job gets no runtime env: each job process joins with its own.
    """

    def __init__(self, ray_cfg: dict, worker_env: dict | None = None, runs_work: bool = True):
        self.cfg = dict(ray_cfg)
        self.worker_env = dict(worker_env or {})  # set for every worker of the job (`worker_env_vars`)
        self.runs_work = runs_work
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
        if self.runs_work:
            configured = dict(self.cfg.get("runtime_env") or {})
            # Fault-injection switches, the endpoint and the run's storage settings travel to workers
            # even on a cluster that was started before this driver (whose workers do not inherit the
            # driver's environment); credentials do not: each node reads its own, from the standard places.
            forwarded = worker_env_vars(os.environ, self.worker_env, configured.get("env_vars"))
            # Inside a Ray job (`ray job submit`, a RayJob) no address means the job's cluster, and the
            # job's own runtime env holds: only what it does not set is added (pipeline/ray_job.py).
            address, kwargs["runtime_env"] = ray_job.connection(address, job_runtime_env(configured, forwarded))
        else:
            # A sweep's driver passes no runtime env of its own, but inside a job it joins the job's cluster too.
            address, _ = ray_job.connection(address, {})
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
            ray.init(address="local", _system_config=dict(PRIVATE_RAY_SYSTEM_CONFIG), **kwargs)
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

    def cluster(self) -> ClusterInfo:
        """The cluster this runtime started or joined: its address (what another driver joins) and
        its CPUs and GPUs in all."""
        import ray

        self.start()
        total = ray.cluster_resources()
        return ClusterInfo(
            ray.get_runtime_context().gcs_address, float(total.get("CPU", 0)), float(total.get("GPU", 0))
        )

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
        """One Ray task per payload; returns manifests in completion order. `progress`: see `collect`."""
        import ray

        self.start()
        # Ray retries nothing itself: collect resubmits by the reason a worker died.
        remote = ray.remote(run_item).options(num_cpus=num_cpus, num_gpus=num_gpus, max_retries=0)
        by_id = {p["item_id"]: p for p in payloads}
        pending = {remote.remote(fn_path, p): p["item_id"] for p in payloads}

        def resubmit(ref, item_id: str) -> None:
            pending[remote.remote(fn_path, by_id[item_id])] = item_id

        return collect(desc, pending, len(payloads), Retries(self.cfg, max_retries), resubmit, progress=progress)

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
        """A pool of `num_actors` actors, each built once, fed items as they free up (`ActorPool`).
        `progress`: see `collect`."""
        self.start()
        pool = ActorPool(desc, setup_path, setup_payload, fn_path, payloads, num_actors, num_cpus, num_gpus)
        return pool.drain(Retries(self.cfg), progress)

    # ----------------------------------------------------------------- Ray Train

    def fit(
        self,
        loop_fn: Callable[[dict], None],
        loop_config: dict,
        num_workers: int | tuple[int, int],
        use_gpu: bool,
        resources_per_worker: dict[str, float],
        storage_path: str,
        max_failures: int = 0,
        world_sizes: Sequence[int] | None = None,
    ) -> Any:
        """Run `loop_fn(loop_config)` on `num_workers` Ray Train workers (TorchTrainer: one torch
        process group, gloo on CPUs, NCCL on GPUs); Ray Train keeps its own records under
        `storage_path/train`. A worker that dies or raises restarts the worker group, `loop_fn`
        again, up to `max_failures` times (pipeline/restarts.py); after that it raises. Returns
        Ray Train's result.

        `num_workers` as `(min, max)` is an elastic range: Ray Train places as many workers as
        there is room for, restarting on fewer after a lost node and growing back when room
        returns, but only ever one of `world_sizes` (the sizes that divide the global batch,
        pipeline/elastic.py).
        """
        # Ctrl-C only sets a flag while this runs, and KeyboardInterrupt is raised here, between
        # Python statements. A KeyboardInterrupt raised by the default handler inside a C++
        # extension's initialiser (importing ray.train.torch initialises torch.distributed's
        # pybind module) escapes as a C++ exception and aborts the process (SIGABRT, seen in CI).
        with _deferred_sigint() as interrupted:
            from ray.train import FailureConfig, RunConfig, ScalingConfig
            from ray.train.torch import TorchTrainer

            trainer_cls = TorchTrainer
            low, high = (num_workers, num_workers) if isinstance(num_workers, int) else map(int, num_workers)
            if low != high:
                from pipeline import elastic

                elastic.check_ray_supports_it()
                trainer_cls = elastic.trainer_class(TorchTrainer, list(world_sizes or range(low, high + 1)))
            interrupted.check()
            self.start()
            interrupted.check()
            # Ray Train's PreemptionWatcher (one more actor per fit, polling the cluster for drain
            # notices) feeds `ray.train.get_preemption_info`, which our loops never read: they
            # checkpoint on their own cadence and a lost node restarts the group from the last one.
            # Off unless the operator's environment sets it (Ray Train passes the driver's value
            # to its controller): one process and ~1.5 s of CPU less per fit.
            os.environ.setdefault(PREEMPTION_WATCHER_ENV, "0")
            trainer = trainer_cls(
                loop_fn,
                train_loop_config=loop_config,
                scaling_config=ScalingConfig(
                    num_workers=low if low == high else (low, high),
                    use_gpu=use_gpu,
                    resources_per_worker=dict(resources_per_worker),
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
