"""`finetune`: latent cache → fine-tuned VACE branch (paper Stage 1a / 1b), on Ray Train (DDP; FSDP on GPUs).

The curriculum is a list of phases (`finetune.order`, default joint then mesh), each a config
under `finetune.phases.NAME` (conf/finetune/{tiny,paper}.yaml). Each phase is its own artifact,
`finetune/{phase}/`, whose provenance includes the content hash of the VACE branch it starts
from (the previous phase's result), so retraining the joint phase invalidates the mesh phase.
A finished phase leaves `vace.safetensors` (the VACE branch only) and `result.json`; the last
phase's file is what `extract` applies (stages/extract.py: backbone_config). A killed run
resumes from the phase's last checkpoint with the same step count (vidihand/finetune.py).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path

from cache_schema import artifact as art
from pipeline.stage import PipelineError, Stage, StageStatus, register
from stages.common import finetune_enabled


def latents_root(cfg: dict) -> Path:
    return Path(cfg["paths"]["root"]) / "latents"


SCHEMA = "vace_finetune"
VERSION = 1
RESULT_FILE = "result.json"
LOOP_RESULT = "loop_result.json"
LOSS_LOG = "losses.jsonl"
STRATEGIES = ("ddp", "fsdp")


def finetune_root(cfg: dict) -> Path:
    return Path(cfg["paths"]["root"]) / "finetune"


def phase_names(cfg: dict) -> list[str]:
    s = cfg.get("finetune") or {}
    order = list(s.get("order") or [])
    missing = [p for p in order if p not in (s.get("phases") or {})]
    if missing:
        raise PipelineError(
            f"finetune.order names phase(s) {missing} without a config under finetune.phases "
            f"(have: {sorted(s.get('phases') or {})})"
        )
    return order


def final_checkpoint(cfg: dict) -> Path | None:
    """The VACE branch the finished curriculum leaves (the last phase's), or None without phases."""
    names = phase_names(cfg)
    return finetune_root(cfg) / names[-1] / "vace.safetensors" if names else None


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


class FinetuneStage(Stage):
    name = "finetune"
    upstream = ("encode",)
    description = "fine-tune the VACE branch on hand overlays (joint, then mesh)"

    def upstream_for(self, ctx) -> tuple[str, ...]:
        cfg = ctx.cfg
        return self.upstream if finetune_enabled(cfg) else ()

    # ----------------------------------------------------------------- per phase

    def phase_settings(self, cfg: dict, name: str):
        from vidihand.finetune import PhaseSettings

        try:
            return PhaseSettings.from_dict(cfg["finetune"]["phases"][name])
        except ValueError as exc:
            raise PipelineError(f"finetune.phases.{name}: {exc}") from None

    def init_checkpoint(self, cfg: dict, name: str) -> Path | None:
        parent = self.phase_settings(cfg, name).init_from
        if parent is None:
            return None
        if parent not in phase_names(cfg) or phase_names(cfg).index(parent) >= phase_names(cfg).index(name):
            raise PipelineError(
                f"finetune.phases.{name}.init_from={parent!r} must name an earlier phase of "
                f"finetune.order {phase_names(cfg)}"
            )
        return finetune_root(cfg) / parent / "vace.safetensors"

    def provenance(self, cfg: dict, name: str) -> dict:
        init = self.init_checkpoint(cfg, name)
        lmeta = art.read_meta(latents_root(cfg))
        runtime = resolved_runtime(cfg)
        return {
            "schema": SCHEMA,
            "version": VERSION,
            "phase": name,
            "backbone": _base_identity(cfg),
            "latents": lmeta.provenance if lmeta else None,
            "settings": self.phase_settings(cfg, name).to_dict(),
            "init_sha256": art.file_sha256(init) if init is not None and init.exists() else None,
            "precision": runtime["precision"],
            "strategy": runtime["strategy"],
            "world_size": int(cfg["finetune"].get("num_workers", 1)),
        }

    def phase_status(self, cfg: dict, name: str) -> StageStatus:
        from vidihand.training import STATE_FILE, latest_checkpoint

        out = finetune_root(cfg) / name
        total = self.phase_settings(cfg, name).steps
        meta = art.read_meta(out)
        if meta is None:
            return StageStatus("missing", 0, total, str(out))
        if meta.provenance != art.stable_hash(self.provenance(cfg, name)):
            return StageStatus("stale", 0, total, f"{out} was trained with another config or start point")
        latest = latest_checkpoint(out)
        step = json.loads((latest / STATE_FILE).read_text())["step"] if latest else 0
        done = step >= total and (out / RESULT_FILE).exists() and (out / "vace.safetensors").exists()
        return StageStatus("complete" if done else "partial", step, total, f"{step} of {total} steps")

    # ----------------------------------------------------------------- stage

    def status(self, ctx) -> StageStatus:
        cfg = ctx.cfg
        if not finetune_enabled(cfg):
            return StageStatus("complete", detail="disabled (finetune.enabled=false)")
        states = [(n, self.phase_status(cfg, n)) for n in phase_names(cfg)]
        done, total = sum(s.done for _, s in states), sum(s.total for _, s in states)
        detail = ", ".join(f"{n}: {s.state} {s.done}/{s.total}" for n, s in states) + f" -> {finetune_root(cfg)}"
        if all(s.state == "complete" for _, s in states):
            return StageStatus("complete", done, total, detail)
        if all(s.state == "missing" for _, s in states):
            return StageStatus("missing", 0, total, detail)
        if any(s.state == "stale" for _, s in states):
            return StageStatus("stale", done, total, detail)
        return StageStatus("partial", done, total, detail)

    def run(self, ctx, runtime) -> int:
        cfg = ctx.cfg
        if not finetune_enabled(cfg):
            print("finetune: skipped (finetune.enabled=false)")
            return 0
        for name in phase_names(cfg):
            status = self.phase_status(cfg, name)
            if status.state == "complete" and not cfg.get("force", False):
                print(f"finetune: phase {name} complete, skipped")
                continue
            self.run_phase(cfg, name, runtime)
        return 0

    def run_phase(self, cfg: dict, name: str, runtime) -> None:
        from ray.train import RunConfig, ScalingConfig
        from ray.train.torch import TorchTrainer

        s = cfg["finetune"]
        out = finetune_root(cfg) / name
        init = self.init_checkpoint(cfg, name)
        if init is not None and not init.exists():
            raise PipelineError(
                f"finetune phase {name} starts from {init}, which does not exist: run the earlier phase"
            )
        self._check_data(cfg, name)
        provenance = self.provenance(cfg, name)
        lock = art.ArtifactLock(out, stale_after_s=float(cfg.get("lock_stale_after_s", 120))).acquire()
        try:
            art.open_or_create(out, SCHEMA, VERSION, provenance, force=bool(cfg.get("force", False)))
            runtime.start()
            rt = resolved_runtime(cfg)
            loop_config = {
                "out_dir": str(out.resolve()),
                "latents_root": str(latents_root(cfg).resolve()),
                "backbone": _plain_backbone(cfg),
                "settings": provenance["settings"],
                "init": str(init.resolve()) if init is not None else None,
                "config_hash": art.stable_hash(provenance),
                "torch_threads": int(s.get("torch_threads", 1)),
                "phase": name,
                **rt,
            }
            workers = int(s.get("num_workers", 1))
            resources = {"CPU": float(s.get("cpus_per_worker", 1))}
            if rt["use_gpu"]:
                resources["GPU"] = 1.0
            trainer = TorchTrainer(
                train_loop,
                train_loop_config=loop_config,
                scaling_config=ScalingConfig(
                    num_workers=workers, use_gpu=rt["use_gpu"], resources_per_worker=resources
                ),
                run_config=RunConfig(storage_path=str((out / "ray_train").resolve()), name="train"),
            )
            started = time.time()
            trainer.fit()  # raises if a worker failed
            loop = json.loads((out / LOOP_RESULT).read_text())
            self._publish(out, loop, provenance, workers, time.time() - started)
        finally:
            lock.release()

    def _check_data(self, cfg: dict, name: str) -> None:
        """Refuse, before any worker starts, a phase that has no segment to learn from."""
        from cache_schema import latents as lat

        ph = self.phase_settings(cfg, name)
        index = lat.LatentCache(latents_root(cfg)).index().to_pylist()
        rows = [
            r
            for r in index
            if r["split"] == ph.split and ph.kind in r["kinds"] and (not ph.datasets or r["dataset"] in ph.datasets)
        ]
        if len(rows) < ph.batch_size * int(cfg["finetune"].get("num_workers", 1)):
            present = sorted({(r["dataset"], r["split"]) for r in index})
            raise PipelineError(
                f"finetune phase {name}: {len(rows)} {ph.kind} segment(s) of split {ph.split!r}"
                + (f" in datasets {ph.datasets}" if ph.datasets else "")
                + f" in {latents_root(cfg)} (it holds (dataset, split) {present}); a phase needs at least "
                "batch_size x num_workers. Fine-tuning needs labelled training segments: for unlabelled footage "
                "pass finetune.enabled=false (and extract.vace_checkpoint=FILE to apply a fine-tuned branch)"
            )

    def _publish(self, out: Path, loop: dict, provenance: dict, workers: int, seconds: float) -> None:
        """The phase's final VACE branch beside its checkpoints, and its result (loss numbers)."""
        from vidihand.finetune import VACE_FILE
        from vidihand.training import latest_checkpoint

        final = out / VACE_FILE
        tmp = final.with_name(f".{final.name}.tmp{os.getpid()}")
        shutil.copyfile(latest_checkpoint(out) / VACE_FILE, tmp)
        os.replace(tmp, final)
        logged = _read_losses(out)
        body = {
            "phase": provenance["phase"],
            "steps": loop["step"],
            "world_size": workers,
            "seconds": seconds,
            "kind": provenance["settings"]["kind"],
            "probe_loss_start": loop.get("probe_start"),
            "probe_loss_end": loop.get("probe_end"),
            "final_losses": loop["losses"],
            "first_logged": logged[0] if logged else None,
            "last_logged": logged[-1] if logged else None,
            "parameters": loop["parameters"],
            "vace_sha256": art.file_sha256(final),
            "provenance": art.stable_hash(provenance),
        }
        art.atomic_write_text(out / RESULT_FILE, json.dumps(body, indent=1))
        print(
            f"finetune: phase {body['phase']} ({body['kind']} overlays) {body['steps']} steps in {seconds:.0f} s; "
            f"probe loss {body['probe_loss_start']:.4f} -> {body['probe_loss_end']:.4f}; "
            f"trainable {loop['parameters']['trainable']:,} / frozen {loop['parameters']['frozen']:,} -> {final}"
        )


_IDENTITY: dict[str, dict] = {}


def _plain_backbone(cfg: dict) -> dict:
    """The backbone group without extraction's sampler settings, and without a VACE checkpoint."""
    return {k: v for k, v in cfg["backbone"].items() if k not in ("sampler", "default_taps")} | {
        "vace_checkpoint": None
    }


def _base_identity(cfg: dict) -> dict:
    """The frozen base model's identity (extract's, without any VACE checkpoint), computed once per config."""
    from stages.extract import backbone_identity

    bb = _plain_backbone(cfg)
    key = art.stable_hash(bb)
    if key not in _IDENTITY:
        _IDENTITY[key] = backbone_identity(bb)
    return _IDENTITY[key]


def _read_losses(out: Path) -> list[dict]:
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


def train_loop(config: dict) -> None:
    """Runs on every Ray Train worker."""
    import ray.train
    import ray.train.torch
    import torch
    import torch.distributed as dist
    from tqdm import tqdm

    from vidihand.finetune import PhaseSettings, train_vace_phase

    torch.set_num_threads(max(1, config["torch_threads"]))
    ctx = ray.train.get_context()
    rank, world = ctx.get_world_rank(), ctx.get_world_size()
    settings = PhaseSettings.from_dict(config["settings"])
    out = Path(config["out_dir"])
    bar = (
        tqdm(total=settings.steps, desc=f"finetune/{config['phase']}", unit="step", file=sys.stderr, mininterval=1.0)
        if rank == 0
        else None
    )

    def log(step: int, scalars: dict) -> None:
        with open(out / LOSS_LOG, "a") as fh:
            fh.write(json.dumps({"step": step, **scalars}) + "\n")
        bar.n = step
        bar.set_postfix(loss=f"{scalars['loss']:.4f}")
        bar.refresh()

    def wrap(model):
        if world == 1:
            return model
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

    result = train_vace_phase(
        out,
        config["backbone"],
        config["latents_root"],
        settings,
        config["config_hash"],
        init_checkpoint=config["init"],
        rank=rank,
        world_size=world,
        device=ray.train.torch.get_device(),
        precision=config["precision"],
        gradient_checkpointing=config["gradient_checkpointing"],
        wrap_model=wrap,
        barrier=(dist.barrier if world > 1 else (lambda: None)),
        log=log,
    )
    if rank == 0:
        bar.close()
        art.atomic_write_text(out / LOOP_RESULT, json.dumps(result))


register(FinetuneStage())
