"""The trained-stage contract: stages whose artifact one library training loop makes, on Ray Train.

`train_decoder` trains one decoder per tap, `finetune` one VACE branch per curriculum phase; each
training run is a `TrainingJob` (its artifact folder, schema, provenance, a plain loop config and
the workers it runs on). A `TrainedStage` implements only what differs between them:

    loop_settings(config)                   on each worker: the loop's settings, from the loop config
    worker_loop(config, settings, worker)   on each worker: run the library loop, return its result
    scalar_log(out_dir)                     rank 0's sink for logged scalars (default: none)
    publish(cfg, job, loop, seconds)        on the driver, once the fit is over: result.json etc.

and the base owns the rest: the writer lock and `open_or_create`, the status (the newest
checkpoint's step against the total, and the result files), `Runtime.fit`, rank 0's progress bar,
reading `loop_result.json` back, the fault callbacks of tests (`+faults.crash_at_step=N`,
pipeline/faults.py), and one failure path: a fit that fails (a worker died or raised) prints what
is kept and the command that resumes, and the stage returns exit code 1.
"""

from __future__ import annotations

import json
import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cache_schema import artifact as art
from cache_schema.checkpoints import CHECKPOINTS, step_folder_name
from cache_schema.layout import LOOP_RESULT, RAY_TRAIN_DIR, RESULT_FILE, ArtifactSchema
from cache_schema.storage import location, staged_output, storage_for, upload_tree
from pipeline import faults, restarts
from pipeline.context import RunContext
from pipeline.resources import worker_range
from pipeline.stage import PipelineError, Stage, StageStatus


@dataclass
class TrainingJob:
    """One training run: the artifact it builds and how its loop runs."""

    out: Path  # the artifact folder
    schema: ArtifactSchema
    provenance: dict
    loop_config: dict  # plain values the stage's worker_loop reads (never Hydra objects)
    num_workers: int | tuple[int, int]  # (min, max): an elastic range (pipeline/elastic.py)
    use_gpu: bool
    resources_per_worker: dict[str, float]
    torch_threads: int  # intra-op threads per worker
    label: str  # the progress bar's title

    @property
    def config_hash(self) -> str:
        return art.stable_hash(self.provenance)


@dataclass
class TrainWorker:
    """What a stage's worker loop gets on each Ray Train rank: pass these to the library loop."""

    rank: int
    world_size: int
    device: Any
    out_dir: Path
    config_hash: str
    log: Callable[[int, dict], None]  # rank 0: the scalar log and the progress bar
    barrier: Callable[[], None]
    after_checkpoint: Callable[[int], None]
    elastic_sizes: list[int] | None = None  # an elastic range's world sizes (the loop cuts short batches alike)


class ScalarLog:
    """Rank 0's sink for the scalars a loop logs; this one keeps nothing."""

    def write(self, step: int, scalars: dict) -> None:
        pass

    def checkpointed(self, step: int) -> None:
        """Called on rank 0 after each checkpoint (before a test's crash): what is logged so far
        must survive a kill from here on."""

    def close(self) -> None:
        pass


class JsonLinesLog(ScalarLog):
    """One JSON line per logged step, appended (a resumed run appends to the same file).

    Through `Storage.appendable`: on an object store, where nothing can be appended to, the lines
    go to a copy on node-local scratch that is uploaded whole (one PUT) after each checkpoint and
    at close. Uploading at checkpoints, not at every step, keeps the object in step with the
    checkpoint a resumed run starts from: the steps logged after it are lost with a kill, as they
    are trained again and logged again by the resumed run. A kill between a checkpoint and its
    upload loses those lines for good (the resumed run starts after them); `_read_losses` takes
    the log as it finds it."""

    def __init__(self, path):
        where = location(path)
        self.path = where
        self._file = storage_for(where.parent).appendable(where.name)

    def write(self, step: int, scalars: dict) -> None:
        with open(self._file.path, "a") as fh:
            fh.write(json.dumps({"step": step, **scalars}) + "\n")

    def checkpointed(self, step: int) -> None:
        self._file.sync()

    def close(self) -> None:
        self._file.close()


class TensorBoardLog(ScalarLog):
    """TensorBoard scalars in a folder. On an object store the event file is written on node-local
    scratch (TensorBoard appends to a file) and uploaded whole after each checkpoint and when the
    log closes, so a killed run keeps its events up to its last checkpoint, as a local one keeps
    what it flushed; each run writes its own event file, so a resumed run adds one beside the
    earlier run's."""

    def __init__(self, folder):
        from torch.utils.tensorboard import SummaryWriter

        self._staged = staged_output(folder)
        self.writer = SummaryWriter(str(self._staged.__enter__()))

    def write(self, step: int, scalars: dict) -> None:
        for key, value in scalars.items():
            self.writer.add_scalar(key, value, step)

    def checkpointed(self, step: int) -> None:
        self.writer.flush()
        folder = self._staged.folder
        if folder is None:  # a local folder: the flushed file is the log
            return
        upload_tree(folder, self._staged.loc)  # the event file so far, whole: one PUT

    def close(self) -> None:
        self.writer.close()
        self._staged.__exit__(None, None, None)


class TrainedStage(Stage):
    """A stage that runs a library training loop on Ray Train (see the module docstring)."""

    progress_key: str = "loss"  # the logged scalar the progress bar shows

    # -- to implement: on each worker ---------------------------------------------------
    def loop_settings(self, config: dict):
        """The loop's settings (a vidihand.training.LoopSettings) from the job's loop config."""
        raise NotImplementedError

    def worker_loop(self, config: dict, settings, worker: TrainWorker) -> dict:
        """Run the library loop on this rank; rank 0's return value becomes `loop_result.json`."""
        raise NotImplementedError

    def scalar_log(self, out_dir: Path) -> ScalarLog:
        return ScalarLog()

    # -- to implement: on the driver ----------------------------------------------------
    def publish(self, ctx: RunContext, job: TrainingJob, loop: dict, seconds: float) -> None:
        """After a finished fit: write the artifact's results from the loop's result."""
        raise NotImplementedError

    # -- shared -------------------------------------------------------------------------
    def training_status(
        self,
        out: Path,
        total: int,
        provenance: Callable[[], dict],
        outputs: tuple[str, ...] = (RESULT_FILE,),
        stale_on_error: bool = False,
    ) -> StageStatus:
        """One training artifact: missing, stale, partial (step of total) or complete.

        Args:
            out: The artifact folder.
            total: The steps a finished run has trained.
            provenance: Computes the provenance this config expects.
            outputs: Files a finished run leaves in `out` (besides its checkpoints).
            stale_on_error: Report a PipelineError of `provenance` (an upstream that does not
                hold what this config needs) as a stale artifact instead of raising it.
        """
        from vidihand.training.checkpoint import checkpoint_step

        meta = art.read_meta(out)
        if meta is None:
            return StageStatus("missing", 0, total, str(out))
        try:
            expected = art.stable_hash(provenance())
        except PipelineError as exc:
            if not stale_on_error:
                raise
            return StageStatus("stale", 0, total, str(exc))
        if meta.provenance != expected:
            return StageStatus("stale", 0, total, f"{out} was trained with another config")
        step = checkpoint_step(out)
        done = step >= total and all((out / name).exists() for name in outputs)
        return StageStatus("complete" if done else "partial", step, total, f"{step} of {total} steps, {out}")

    def train(self, ctx: RunContext, runtime, job: TrainingJob) -> int:
        """Build (or resume) one training artifact; returns 0, or 1 when the fit failed."""
        lock = art.ArtifactLock(job.out, stale_after_s=ctx.lock_stale_after_s).acquire()
        try:
            art.open_or_create(job.out, job.schema.name, job.schema.version, job.provenance, force=ctx.force)
            runtime.start()
            config = {
                "loop": job.loop_config,
                "out_dir": str(job.out.resolve()),
                "config_hash": job.config_hash,
                "torch_threads": job.torch_threads,
                "label": job.label,
            }
            sizes = config["world_sizes"] = self.world_sizes(job)
            attempts = config["attempt_log"] = restarts.start_attempt_log()
            started = time.time()
            try:
                runtime.fit(
                    _train_loop_per_worker(self, self.after_checkpoint(ctx)),
                    config,
                    job.num_workers,
                    job.use_gpu,
                    job.resources_per_worker,
                    ray_train_storage(job.out),
                    self.max_failures(ctx),
                    sizes,
                )
            except Exception as exc:  # a worker died or raised: the checkpoints up to then are kept
                restarts.record(self.name, job.out, attempts, started, runtime, failed=True)
                print(self.failure_message(ctx, job, exc), file=sys.stderr)
                return 1
            restarts.record(self.name, job.out, attempts, started, runtime, failed=False)
            # Rank 0 left its final numbers beside the checkpoints (Ray Train keeps metrics only
            # with checkpoints, and ours live in the artifact, not in Ray's storage).
            loop = json.loads((job.out / LOOP_RESULT).read_text())
            self.publish(ctx, job, loop, time.time() - started)
            return 0
        finally:
            lock.release()
            ctx.forget()  # this artifact changed: downstream plans must read it again

    def world_sizes(self, job: TrainingJob) -> list[int]:
        """The world sizes of the job's worker range that keep its global batch (one for a fixed
        count): an elastic fit runs only on these, each rank recomputing its micro-batch and
        accumulation from the same global batch (vidihand/training/batching.py)."""
        from vidihand.training.batching import usable_world_sizes

        low, high = worker_range(job.num_workers)
        s = self.loop_settings(job.loop_config)
        return usable_world_sizes(s.batch_size, low, high, s.grad_accum, s.micro_batch)

    def max_failures(self, ctx: RunContext) -> int:
        """Ray Train restarts of a fit (`NAME.max_failures`); none under a test's `faults.crash_at_step`,
        which stands for the whole run being killed (its rerun is what such a test checks)."""
        if (ctx.cfg.get("faults") or {}).get("crash_at_step") is not None:
            return 0
        return int(self.settings(ctx).get("max_failures", 0))

    def after_checkpoint(self, ctx: RunContext) -> Callable[[int], None]:
        """What every rank calls after each checkpoint: a test's crash (`faults.crash_at_step`), else nothing."""
        cfg = ctx.cfg
        step = (cfg.get("faults") or {}).get("crash_at_step")
        stall = (cfg.get("faults") or {}).get("stall_at_step")
        if stall is not None:
            return faults.stall_at_step(stall, (cfg.get("faults") or {}).get("stall_marker"))
        return faults.crash_at_step(step) if step is not None else _carry_on

    def failure_message(self, ctx: RunContext, job: TrainingJob, exc: Exception) -> str:
        """One paragraph: what failed, what the artifact keeps, the command that resumes."""
        from vidihand.training.checkpoint import checkpoint_step

        lines = str(exc).strip().splitlines()
        last = lines[-1] if lines else ""
        if len(last) > 200:  # Ray's explanations of a dead worker run on: its first sentence says it
            last = last.split(". ")[0].rstrip(".")
        reason = f"{type(exc).__name__}: {last}" if last else type(exc).__name__
        step = checkpoint_step(job.out)
        if step:
            kept = f"it keeps the checkpoints up to step {step} ({job.out / CHECKPOINTS / step_folder_name(step)})"
        else:
            kept = "no checkpoint was written yet, so a rerun starts at step 0"
        return (
            f"{self.name}: training failed ({reason}). The artifact {job.out} is left as it is: {kept}. "
            f"Resume with: {self.resume_command(ctx)}"
        )

    def resume_command(self, ctx: RunContext) -> str:
        """`python -m pipeline run stage=NAME` with this job's overrides (less any test fault)."""
        overrides = _job_overrides()
        if overrides is None:
            return f"python -m pipeline run stage={self.name} (with the same overrides as this run)"
        kept = [o for o in overrides if _override_key(o) != "stage" and _override_key(o).split(".")[0] != "faults"]
        return " ".join(["python -m pipeline run", f"stage={self.name}", *map(shlex.quote, kept)])


def ray_train_storage(out) -> str:
    """Ray Train's own storage folder. Ray Train keeps nothing of ours (checkpoints, metrics and
    results live in the artifact), so for an artifact on an object store it is node-local scratch:
    Ray Train would otherwise need pyarrow's S3 client, which ignores AWS_ENDPOINT_URL."""
    return str(storage_for(out).work_folder(RAY_TRAIN_DIR).resolve())  # on disk: the artifact's own folder


# --------------------------------------------------------------------------- worker side


def _carry_on(step: int) -> None:
    """The after-checkpoint callback of a run without faults."""


def _train_loop_per_worker(stage: TrainedStage, after_checkpoint: Callable[[int], None]) -> Callable[[dict], None]:
    def train_loop(config: dict) -> None:
        _run_worker(stage, after_checkpoint, config)

    return train_loop


def _run_worker(stage: TrainedStage, after_checkpoint: Callable[[int], None], config: dict) -> None:
    """Runs on every Ray Train worker: the stage's loop, with rank 0's scalar log and progress bar."""
    import ray.train
    import ray.train.torch
    import torch
    import torch.distributed as dist
    from tqdm import tqdm

    torch.set_num_threads(max(1, config["torch_threads"]))
    ctx = ray.train.get_context()
    rank, world = ctx.get_world_rank(), ctx.get_world_size()
    settings = stage.loop_settings(config["loop"])
    out = location(config["out_dir"])
    sink = bar = None
    if rank == 0:
        sink = stage.scalar_log(out)
        bar = tqdm(total=settings.steps, desc=config["label"], unit="step", file=sys.stderr, mininterval=1.0)

    from vidihand.training.checkpoint import checkpoint_step

    # This attempt, for the run record of a fit Ray Train restarts or resizes: the loop resumes from
    # `latest`, its global batch spread over this attempt's world size (the loop derives the same plan).
    plan = settings.plan(world)
    shape = {"world_size": world, "grad_accum": plan.grad_accum, "micro_batch": plan.micro_batch}
    restarts.report_attempt(config["attempt_log"], rank, world, checkpoint_step(out) if rank == 0 else 0, shape)

    def log(step: int, scalars: dict) -> None:
        config["attempt_log"].reached.remote(step)
        sink.write(step, scalars)
        bar.n = step
        bar.set_postfix(loss=f"{scalars[stage.progress_key]:.4f}")
        bar.refresh()

    def no_barrier() -> None:
        pass

    def checkpointed(step: int) -> None:
        if sink is not None:  # rank 0: the log is kept up to this checkpoint before any fault
            sink.checkpointed(step)
        after_checkpoint(step)

    worker = TrainWorker(
        rank=rank,
        world_size=world,
        device=ray.train.torch.get_device(),
        out_dir=out,
        config_hash=config["config_hash"],
        log=log,
        barrier=dist.barrier if world > 1 else no_barrier,
        after_checkpoint=checkpointed,
        elastic_sizes=config["world_sizes"] if len(config["world_sizes"]) > 1 else None,
    )
    result = stage.worker_loop(config["loop"], settings, worker)
    if rank == 0:
        sink.close()
        bar.close()
        art.atomic_write_text(out / LOOP_RESULT, json.dumps({**result, **shape}))  # the last attempt's shape


# --------------------------------------------------------------------------- the resume command


def _job_overrides() -> list[str] | None:
    """The Hydra overrides of the running job (in a sweep: this job's), or None outside the CLI."""
    try:
        from hydra.core.hydra_config import HydraConfig
    except ImportError:
        return None
    if not HydraConfig.initialized():
        return None
    return list(HydraConfig.get().overrides.task)


def _override_key(override: str) -> str:
    """`+faults.crash_at_step=3` -> `faults.crash_at_step`."""
    return override.split("=", 1)[0].lstrip("+~")
