"""The Ray runtime: start or join Ray, run a stage's work items on tasks or on an actor pool.

Work functions are named by dotted path (`"stages.decode:decode_item"`) and imported inside
the worker, so nothing but small plain payloads travels through Ray. Each returns a small
manifest dict; the wrapper adds where and how long it ran. A deterministic failure is caught
in the worker and comes back as a manifest with `ok: False`; a worker that dies (kill -9, lost
node) is retried by Ray up to `ray.max_retries` times.
"""

from __future__ import annotations

import importlib
import logging
import os
import socket
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from tqdm import tqdm

log = logging.getLogger(__name__)


def resolve(path: str) -> Callable:
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


def _describe(exc: BaseException) -> str:
    """The error message a user needs; a short traceback only for unexpected exception types."""
    expected = {"SourceError", "ValueError", "ArtifactError", "TableError", "FileNotFoundError"}
    text = f"{type(exc).__name__}: {exc}"
    if type(exc).__name__ not in expected:
        text += "\n" + "".join(traceback.format_exception(exc)[-3:])
    return text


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

    def __init__(self, ray_cfg: dict):
        self.cfg = dict(ray_cfg)
        self._started = False

    def start(self) -> None:
        """Join the cluster `address` names (`ray=cluster`, `ray.address=...`), or else start a
        private local instance; never join a Ray that happens to run on this machine."""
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
        runtime_env = dict(self.cfg.get("runtime_env") or {})
        # Fault-injection switches travel to workers even on a cluster that was started
        # before this driver (whose workers do not inherit the driver's environment).
        forwarded = {k: v for k, v in os.environ.items() if k.startswith("VIDIHAND_")}
        if forwarded:
            runtime_env["env_vars"] = {**forwarded, **dict(runtime_env.get("env_vars") or {})}
        if runtime_env:
            kwargs["runtime_env"] = runtime_env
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
        retries = self.cfg.get("max_retries", 3) if max_retries is None else max_retries
        remote = ray.remote(run_item).options(
            num_cpus=num_cpus, num_gpus=num_gpus, max_retries=retries, retry_exceptions=False
        )
        pending = {remote.remote(fn_path, p): p["item_id"] for p in payloads}
        return self._drain(desc, pending, len(payloads), progress=progress)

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
        retries = self.cfg.get("max_retries", 3)
        actor_cls = ray.remote(_Worker).options(
            num_cpus=num_cpus, num_gpus=num_gpus, max_restarts=retries, max_task_retries=retries
        )
        count = max(1, min(num_actors, len(payloads)))
        actors = [actor_cls.remote(setup_path, setup_payload) for _ in range(count)]
        queue = list(payloads)
        pending: dict = {}
        owner: dict = {}

        def feed(actor) -> None:
            if queue:
                payload = queue.pop(0)
                ref = actor.run.remote(fn_path, payload)
                pending[ref] = payload["item_id"]
                owner[ref] = actor

        def on_done(ref, died: bool) -> None:
            actor = owner.pop(ref)
            if died:  # Ray gave up restarting it: its item is reported, the queue moves to a new actor
                actors.remove(actor)
                actor = actor_cls.remote(setup_path, setup_payload)
                actors.append(actor)
            feed(actor)

        for actor in actors:
            feed(actor)
        try:
            return self._drain(desc, pending, len(payloads), on_done=on_done, progress=progress)
        finally:
            for actor in actors:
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
    ) -> Any:
        """Run `loop_fn(loop_config)` on `num_workers` Ray Train workers (TorchTrainer: one torch
        process group, gloo on CPUs, NCCL on GPUs); Ray Train keeps its own records under
        `storage_path/train`. Raises when a worker dies or raises; returns Ray Train's result.
        """
        from ray.train import RunConfig, ScalingConfig
        from ray.train.torch import TorchTrainer

        self.start()
        trainer = TorchTrainer(
            loop_fn,
            train_loop_config=loop_config,
            scaling_config=ScalingConfig(
                num_workers=num_workers, use_gpu=use_gpu, resources_per_worker=dict(resources_per_worker)
            ),
            run_config=RunConfig(storage_path=str(storage_path), name="train"),
        )
        return trainer.fit()

    # ----------------------------------------------------------------- progress

    def _drain(
        self,
        desc: str,
        pending: dict,
        total: int,
        on_done: Callable | None = None,
        progress: Progress | None = None,
    ) -> list[dict]:
        """Wait for every ref, with one progress bar (done/total, rate, ETA) over all workers.

        The bar counts items, or, with `progress`, the units it counts (e.g. video frames): polled
        here on the driver about once a second and after each finished item, so a stage whose
        items are long shows work finished inside them without any message from the workers.
        """
        import ray

        manifests: list[dict] = []
        if progress is None:
            bar = tqdm(total=total, desc=desc, unit="item", dynamic_ncols=True, mininterval=0.5)
        else:
            done = progress.poll()  # a resumed run's finished work: not part of the rate
            bar = tqdm(total=progress.total, initial=done, desc=desc, unit=progress.unit, dynamic_ncols=True)
            bar.set_postfix_str(f"0/{total} items", refresh=False)
        try:
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=1.0)
                for ref in ready:
                    item_id = pending.pop(ref)
                    died = False
                    try:
                        manifest = ray.get(ref)
                    except Exception as exc:  # the worker died more often than Ray retries
                        died = True
                        manifest = {
                            "item": item_id,
                            "ok": False,
                            "error": f"worker died while running this item ({type(exc).__name__}: "
                            f"{str(exc).splitlines()[0] if str(exc) else ''}); rerun to retry",
                        }
                    manifests.append(manifest)
                    if progress is None:
                        bar.update(1)
                    else:
                        bar.set_postfix_str(f"{len(manifests)}/{total} items", refresh=False)
                    if on_done is not None:
                        on_done(ref, died)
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
