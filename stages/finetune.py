"""`finetune`: latent cache → fine-tuned VACE branch (paper Stage 1a / 1b), on Ray Train (DDP; FSDP on GPUs).

The curriculum is a list of phases (`finetune.order`, default joint then mesh), each a config
under `finetune.phases.NAME` (conf/finetune/{tiny,paper}.yaml). Each phase is its own artifact,
`finetune/{phase}/`, whose provenance includes the content hash of the VACE branch it starts
from (the previous phase's result), so retraining the joint phase invalidates the mesh phase.
A finished phase leaves `vace.safetensors` (the VACE branch only) and `result.json`; the last
phase's file is what `extract` applies (stages/extract.py: backbone_config). A killed run
resumes from the phase's last checkpoint with the same step count (vidihand/finetune/loop.py).
The Ray Train skeleton is pipeline/trained.py's.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

from cache_schema import artifact as art
from cache_schema import latents as lat
from cache_schema.checkpoints import VACE_FILE
from cache_schema.layout import FINETUNE, LOSS_LOG, RESULT_FILE, RunLayout
from cache_schema.storage import Location, StorageError, location, on_object_store
from pipeline.context import RunContext
from pipeline.identity import backbone_identity, with_recorded_weights
from pipeline.resources import fit_workers, worker_range
from pipeline.stage import PipelineError, StageStatus, register
from pipeline.trained import JsonLinesLog, TrainedStage, TrainingJob, TrainWorker
from stages.common import finetune_enabled, finetune_phases, split_problems, unknown_datasets
from vidihand.training.settings import CADENCE_ONLY

STRATEGIES = ("ddp", "fsdp")
RESOURCE_SETTINGS = ("grad_accum", "micro_batch")  # how the global batch is spread: not provenance


def _is_path(value: str) -> bool:
    """An init_from that names a file rather than a phase."""
    return "/" in value or value.endswith(".safetensors")


def resolved_runtime(cfg: dict) -> dict:
    """Precision and gradient checkpointing with `auto` resolved: bf16 + checkpointing on GPUs."""
    s = cfg.get("finetune") or {}
    use_gpu = bool(s.get("use_gpu", False))
    strategy = str(s.get("strategy", "ddp"))
    if strategy not in STRATEGIES:
        raise PipelineError(f"finetune.strategy must be one of {STRATEGIES}, got {strategy!r}")
    if strategy == "fsdp" and not use_gpu:
        raise PipelineError("finetune.strategy=fsdp needs GPUs (finetune.use_gpu=true); use ddp on CPUs")
    precision = str(s.get("precision", "auto"))
    precision = ("bf16" if use_gpu else "fp32") if precision == "auto" else precision
    if precision not in ("bf16", "fp32"):
        raise PipelineError(f"finetune.precision must be auto, bf16 or fp32, got {precision!r}")
    checkpointing = s.get("gradient_checkpointing", "auto")
    checkpointing = use_gpu if checkpointing == "auto" else bool(checkpointing)
    return {"use_gpu": use_gpu, "strategy": strategy, "precision": precision, "gradient_checkpointing": checkpointing}


class FinetuneStage(TrainedStage):
    object_store = True  # latents, checkpoints, log and results through cache_schema/storage/
    name = "finetune"
    upstream = ("encode",)
    description = "fine-tune the VACE branch on hand overlays (joint, then mesh)"
    progress_key = "loss"

    def upstream_for(self, ctx: RunContext) -> tuple[str, ...]:
        cfg = ctx.cfg
        return self.upstream if finetune_enabled(cfg) else ()

    def config_problems(self, ctx: RunContext, running: frozenset[str]) -> list[str]:
        """Phases that cannot train on what this run encodes: a dataset it does not decode (the
        paper's Stage 1a trains on EgoDex, which an ARCTIC run lacks), a kind or split `encode`
        leaves out, a start (`init_from`) that is neither an earlier phase nor a file; and the
        runtime switches. All known before `decode` and `encode` run."""
        cfg = ctx.cfg
        if not finetune_enabled(cfg):
            return []
        try:
            order = finetune_phases(cfg)
        except PipelineError as exc:
            return [str(exc)]
        found = []
        try:
            resolved_runtime(cfg)
        except PipelineError as exc:
            found.append(str(exc))
        encode = cfg.get("encode") or {}
        remedy = (
            f", or fine-tune only the phases this run can feed (finetune.order={order}: e.g. finetune.order=[mesh] "
            "with finetune.phases.mesh.init_from=null or =FILE.safetensors), or pass finetune.enabled=false"
        )
        for name in order:
            key = f"finetune.phases.{name}"
            try:
                ph = self.phase_settings(ctx, name)
                self.init_checkpoint(ctx, name)  # an earlier phase of the order, or a file that exists
            except PipelineError as exc:
                found.append(str(exc))
                continue
            if ph.kind not in (encode.get("kinds") or []):
                found.append(
                    f"{key}.kind={ph.kind}: encode.kinds={list(encode.get('kinds') or [])} does not encode those "
                    f"targets; add {ph.kind} to encode.kinds"
                )
            if ph.split not in (encode.get("splits") or []):
                found.append(
                    f"{key}.split={ph.split}: encode.splits={list(encode.get('splits') or [])} does not encode that "
                    f"split; add it to encode.splits"
                )
            problem = unknown_datasets(f"{key}.datasets", ph.datasets, cfg)
            if problem:
                found.append(problem + remedy)
                continue
            found += split_problems(f"{key}.datasets", ph.datasets or sorted(ph.dataset_weights or {}), ph.split, cfg)
            weights = sorted(ph.dataset_weights or {})
            problem = unknown_datasets(
                f"{key}.dataset_weights", weights, cfg, within=ph.datasets, within_key=f"{key}.datasets"
            )
            if problem:
                found.append(problem + f", or pass {key}.dataset_weights=null (every segment once per epoch)")
        return found

    # ----------------------------------------------------------------- per phase

    def phase_settings(self, ctx: RunContext, name: str):
        from vidihand.finetune.settings import PhaseSettings

        cfg = ctx.cfg
        try:
            return PhaseSettings.from_dict(cfg["finetune"]["phases"][name])
        except ValueError as exc:
            raise PipelineError(f"finetune.phases.{name}: {exc}") from None

    def init_checkpoint(self, ctx: RunContext, name: str) -> Location | None:
        """The VACE branch a phase starts from: an earlier phase's result, or an external file (a
        local path, or an object-store URL: `s3://…/vace.safetensors`)."""
        cfg = ctx.cfg
        parent = self.phase_settings(ctx, name).init_from
        if parent is None:
            return None
        order = finetune_phases(cfg)
        if parent in order and order.index(parent) < order.index(name):
            return RunLayout.of(cfg).finetune_phase(parent) / VACE_FILE
        if _is_path(parent):
            try:
                path = location(parent) if on_object_store(parent) else Path(parent).expanduser()
            except StorageError as exc:  # a URL of a scheme the storage layer does not take (http://)
                raise PipelineError(f"finetune.phases.{name}.init_from: {exc}") from None
            if not path.is_file():
                raise PipelineError(
                    f"finetune.phases.{name}.init_from={parent}: no such file; give the VACE-branch safetensors "
                    "of a finished phase (e.g. RUN/finetune/joint/vace.safetensors) or an earlier phase name"
                )
            return path
        raise PipelineError(
            f"finetune.phases.{name}.init_from={parent!r} must name an earlier phase of finetune.order "
            f"{order} or a VACE-branch .safetensors file"
        )

    def num_workers(self, ctx: RunContext, name: str) -> int | tuple[int, int]:
        """The phase's workers: finetune.phase_workers.NAME, else finetune.num_workers; N, or an
        elastic `(min, max)` (pipeline/elastic.py)."""
        s = ctx.cfg["finetune"]
        per_phase = (s.get("phase_workers") or {}).get(name)
        return fit_workers(per_phase if per_phase is not None else s.get("num_workers", 1))

    def provenance(self, ctx: RunContext, name: str) -> dict:
        """What a phase's bytes depend on. Not its resources (workers, GPUs, strategy, accumulation):
        the global batch fixes the data and noise of every step (vidihand/training/batching.py), so
        they change the result by float noise only and a finished phase is reused on other resources."""
        cfg = ctx.cfg
        init = self.init_checkpoint(ctx, name)
        lmeta = art.read_meta(RunLayout.of(cfg).latents)
        runtime = resolved_runtime(cfg)
        settings = self.phase_settings(ctx, name).to_dict()
        for key in (*RESOURCE_SETTINGS, *CADENCE_ONLY):
            settings.pop(key, None)
        if settings["init_from"] is not None and init is not None and _is_path(settings["init_from"]):
            settings["init_from"] = "file"  # the file is identified by its hash below, not by where it lies
        return {
            "schema": FINETUNE.name,
            "version": FINETUNE.version,
            "phase": name,
            "backbone": _base_identity(ctx),
            "latents": lmeta.provenance if lmeta else None,
            "settings": settings,
            "init_sha256": art.file_sha256(init) if init is not None and init.exists() else None,
            "precision": runtime["precision"],
        }

    def phase_status(self, ctx: RunContext, name: str) -> StageStatus:
        cfg = ctx.cfg
        total = self.phase_settings(ctx, name).steps
        return self.training_status(
            RunLayout.of(cfg).finetune_phase(name),
            total,
            lambda: self.provenance(ctx, name),
            outputs=(RESULT_FILE, VACE_FILE),
        )

    # ----------------------------------------------------------------- stage

    def status(self, ctx: RunContext) -> StageStatus:
        cfg = ctx.cfg
        if not finetune_enabled(cfg):
            return StageStatus("complete", detail="disabled (finetune.enabled=false)")
        states = [(n, self.phase_status(ctx, n)) for n in finetune_phases(cfg)]
        done, total = sum(s.done for _, s in states), sum(s.total for _, s in states)
        detail = ", ".join(f"{n}: {s.state} {s.done}/{s.total}" for n, s in states)
        detail += f" -> {RunLayout.of(cfg).finetune}"
        if all(s.state == "complete" for _, s in states):
            return StageStatus("complete", done, total, detail)
        if all(s.state == "missing" for _, s in states):
            return StageStatus("missing", 0, total, detail)
        if any(s.state == "stale" for _, s in states):
            return StageStatus("stale", done, total, detail)
        return StageStatus("partial", done, total, detail)

    def run(self, ctx: RunContext, runtime) -> int:
        cfg = ctx.cfg
        if not finetune_enabled(cfg):
            print("finetune: skipped (finetune.enabled=false)")
            return 0
        for name in finetune_phases(cfg):
            status = self.phase_status(ctx, name)
            if status.state == "complete" and not ctx.force:
                print(f"finetune: phase {name} complete, skipped")
                continue
            code = self.run_phase(ctx, name, runtime)
            if code != 0:
                return code
        return 0

    def run_phase(self, ctx: RunContext, name: str, runtime) -> int:
        cfg = ctx.cfg
        s = cfg["finetune"]
        init = self.init_checkpoint(ctx, name)
        if init is not None and not init.exists():
            raise PipelineError(
                f"finetune phase {name} starts from {init}, which does not exist: run the earlier phase"
            )
        self._check_data(ctx, name)
        workers = self.num_workers(ctx, name)
        try:  # both ends of an elastic range (pipeline/settings.py refuses the rest before any stage runs)
            for world in sorted(set(worker_range(workers))):
                self.phase_settings(ctx, name).plan(world, key=f"finetune.phases.{name}.batch_size")
        except ValueError as exc:
            raise PipelineError(f"{exc} (finetune.phase_workers.{name} / finetune.num_workers={workers})") from None
        provenance = self.provenance(ctx, name)
        rt = resolved_runtime(cfg)
        resources = {"CPU": float(s.get("cpus_per_worker", 1))}
        if rt["use_gpu"]:
            resources["GPU"] = 1.0
        job = TrainingJob(
            out=RunLayout.of(cfg).finetune_phase(name),
            schema=FINETUNE,
            provenance=provenance,
            loop_config={
                "latents_root": str(RunLayout.of(cfg).latents.resolve()),
                "backbone": with_recorded_weights(_plain_backbone(cfg), _base_identity(ctx)),
                "settings": self.phase_settings(ctx, name).to_dict(),
                "init": str(init.resolve()) if init is not None else None,
                **rt,
            },
            num_workers=workers,
            use_gpu=rt["use_gpu"],
            resources_per_worker=resources,
            torch_threads=int(s.get("torch_threads", 1)),
            label=f"finetune/{name}",
        )
        return self.train(ctx, runtime, job)

    def _check_data(self, ctx: RunContext, name: str) -> None:
        """Refuse, before any worker starts, a phase that has no segment to learn from."""
        cfg = ctx.cfg
        ph = self.phase_settings(ctx, name)
        latents = RunLayout.of(cfg).latents
        index = lat.LatentCache(latents).index().to_pylist()
        rows = [
            r
            for r in index
            if r["split"] == ph.split and ph.kind in r["kinds"] and (not ph.datasets or r["dataset"] in ph.datasets)
        ]
        if len(rows) < ph.batch_size:
            present = sorted({(r["dataset"], r["split"]) for r in index})
            raise PipelineError(
                f"finetune phase {name}: {len(rows)} {ph.kind} segment(s) of split {ph.split!r}"
                + (f" in datasets {ph.datasets}" if ph.datasets else "")
                + f" in {latents} (it holds (dataset, split) {present}); a phase needs at least "
                "batch_size (the global batch). Fine-tuning needs labelled training segments: for unlabelled footage "
                "pass finetune.enabled=false (and extract.vace_checkpoint=FILE to apply a fine-tuned branch)"
            )

    # ----------------------------------------------------------------- on each worker

    def loop_settings(self, config: dict):
        from vidihand.finetune.settings import PhaseSettings

        return PhaseSettings.from_dict(config["settings"])

    def scalar_log(self, out_dir: Path) -> JsonLinesLog:
        return JsonLinesLog(out_dir / LOSS_LOG)

    def worker_loop(self, config: dict, settings, worker: TrainWorker) -> dict:
        from vidihand.finetune.loop import train_vace_phase

        def wrap(model):
            if worker.world_size == 1:
                return model
            import ray.train.torch

            if config["strategy"] == "fsdp":
                from diffusers.models.transformers.transformer_wan import WanTransformerBlock
                from diffusers.models.transformers.transformer_wan_vace import WanVACETransformerBlock
                from torch.distributed.fsdp.wrap import ModuleWrapPolicy

                # One FSDP unit per block; use_orig_params because frozen and trainable tensors share units.
                kwargs = {
                    "use_orig_params": True,
                    "auto_wrap_policy": ModuleWrapPolicy({WanTransformerBlock, WanVACETransformerBlock}),
                }
                return ray.train.torch.prepare_model(
                    model, move_to_device=False, parallel_strategy="fsdp", parallel_strategy_kwargs=kwargs
                )
            return ray.train.torch.prepare_model(model, move_to_device=False, parallel_strategy="ddp")

        return train_vace_phase(
            worker.out_dir,
            config["backbone"],
            config["latents_root"],
            settings,
            worker.config_hash,
            init_checkpoint=config["init"],
            rank=worker.rank,
            world_size=worker.world_size,
            device=worker.device,
            precision=config["precision"],
            gradient_checkpointing=config["gradient_checkpointing"],
            wrap_model=wrap,
            barrier=worker.barrier,
            log=worker.log,
            after_checkpoint=worker.after_checkpoint,
        )

    # ----------------------------------------------------------------- on the driver

    def publish(self, ctx: RunContext, job: TrainingJob, loop: dict, seconds: float) -> None:
        """The phase's final VACE branch beside its checkpoints, and its result (loss numbers)."""
        from vidihand.training.checkpoint import latest_checkpoint

        out, provenance = job.out, job.provenance
        final = out / VACE_FILE
        if on_object_store(final):  # no rename there: one GET of the checkpoint's copy, one PUT
            data = (latest_checkpoint(out) / VACE_FILE).read_bytes()
            final.write_bytes(data)
            vace_sha256 = hashlib.sha256(data).hexdigest()  # what file_sha256 reads back, without a GET
        else:
            tmp = final.with_name(f".{final.name}.tmp{os.getpid()}")
            shutil.copyfile(latest_checkpoint(out) / VACE_FILE, tmp)
            os.replace(tmp, final)
            vace_sha256 = art.file_sha256(final)
        logged = _read_losses(out)
        body = {
            "phase": provenance["phase"],
            "steps": loop["step"],
            # How the last attempt spread the global batch (an elastic phase may end on fewer workers).
            "world_size": loop["world_size"],
            "grad_accum": loop["grad_accum"],
            "micro_batch": loop["micro_batch"],
            "init_from": job.loop_config["init"],
            "init_sha256": provenance["init_sha256"],
            "seconds": seconds,
            "kind": provenance["settings"]["kind"],
            "probe_loss_start": loop.get("probe_start"),
            "probe_loss_end": loop.get("probe_end"),
            "final_losses": loop["losses"],
            "first_logged": logged[0] if logged else None,
            "last_logged": logged[-1] if logged else None,
            "parameters": loop["parameters"],
            "datasets_drawn": loop.get("drawn"),  # {dataset: segments} the phase trained on
            "vace_sha256": vace_sha256,
            "provenance": job.config_hash,
        }
        art.atomic_write_text(out / RESULT_FILE, json.dumps(body, indent=1))
        print(
            f"finetune: phase {body['phase']} ({body['kind']} overlays) {body['steps']} steps in {seconds:.0f} s; "
            f"probe loss {body['probe_loss_start']:.4f} -> {body['probe_loss_end']:.4f}; "
            f"trainable {loop['parameters']['trainable']:,} / frozen {loop['parameters']['frozen']:,} -> {final}"
        )


def _plain_backbone(cfg: dict) -> dict:
    """The backbone group without extraction's sampler settings, and without a VACE checkpoint."""
    return {k: v for k, v in cfg["backbone"].items() if k not in ("sampler", "default_taps")} | {
        "vace_checkpoint": None
    }


def _base_identity(ctx: RunContext) -> dict:
    """The frozen base model's identity (extract's, without any VACE checkpoint), computed once per run."""
    bb = _plain_backbone(ctx.cfg)
    return ctx.once(("backbone_identity", art.stable_hash(bb)), lambda: backbone_identity(bb))


def _read_losses(out: Location) -> list[dict]:
    """The logged steps, one entry per step (a resumed run may have logged a step twice: last wins)."""
    path = out / LOSS_LOG
    if not path.exists():
        return []
    by_step = {}
    for line in path.read_text().splitlines():
        if line.strip():
            entry = json.loads(line)
            by_step[entry["step"]] = entry
    return [by_step[k] for k in sorted(by_step)]


register(FinetuneStage())
