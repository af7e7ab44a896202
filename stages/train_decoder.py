"""`train_decoder`: feature cache → decoder checkpoint, on Ray Train (TorchTrainer + DDP).

One output folder per tap, `decoders/{tap}/`, so a Hydra multirun over `decoder.tap` trains one
decoder per tap from one cache; after each run `decoders/summary.md` tabulates every tap
trained so far. A killed run resumes from its last checkpoint, same step count, same data
position (vidihand/training.py). Every rank writes nothing but rank 0's checkpoints and
TensorBoard scalars.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from cache_schema import artifact as art
from cache_schema import features as feat
from pipeline.stage import PipelineError, Stage, StageStatus, register
from stages.common import hand_model_folder, hand_model_hash

SCHEMA = "decoder_checkpoint"
VERSION = 1
RESULT_FILE = "result.json"
LOOP_RESULT = "loop_result.json"


def decoders_root(cfg: dict) -> Path:
    return Path(cfg["paths"]["root"]) / "decoders"


def decoder_dir(cfg: dict) -> Path:
    return decoders_root(cfg) / cfg["decoder"]["tap"]


def decoder_config(cfg: dict, channels: int) -> dict:
    """The DecoderConfig dict: preset + overrides, input width from the cache."""
    return {
        "preset": cfg["decoder"].get("preset", "tiny"),
        **(cfg["decoder"].get("model") or {}),
        "in_channels": int(channels),
    }


def train_settings(cfg: dict) -> dict:
    """decoder.train, with a composed dataset's `sampling_weights` when none are given."""
    train = dict(cfg["decoder"].get("train") or {})
    if train.get("dataset_weights") is None and cfg["dataset"].get("sampling_weights"):
        train["dataset_weights"] = dict(cfg["dataset"]["sampling_weights"])
    return train


def feature_channels(features_root: Path) -> int:
    try:
        return int(feat.FeatureCache(features_root).attrs()["channels"])
    except Exception:
        raise PipelineError(f"{features_root}: no feature cache; run python -m pipeline run stage=extract") from None


class TrainDecoderStage(Stage):
    name = "train_decoder"
    upstream = ("extract",)
    description = "train the dual-branch hand decoder on one cached tap"

    def provenance(self, cfg: dict) -> dict:
        froot = Path(cfg["paths"]["root"]) / "features"
        fmeta = art.read_meta(froot)
        tap = cfg["decoder"]["tap"]
        if fmeta is not None and tap not in feat.FeatureCache(froot).taps():
            raise PipelineError(
                f"decoder.tap={tap} is not in the feature cache (taps: {feat.FeatureCache(froot).taps()}); "
                f"add it: python -m pipeline run stage=extract extract.taps=[...,{tap}]"
            )
        return {
            "schema": SCHEMA,
            "version": VERSION,
            "features": fmeta.provenance if fmeta else None,
            "tap": tap,
            "decoder": decoder_config(cfg, feature_channels(froot)) if fmeta else None,
            "train": train_settings(cfg),
            "hand_model_sha256": hand_model_hash(hand_model_folder(cfg)),
            "world_size": int(dict(cfg.get(self.name) or {}).get("num_workers", 1)),
        }

    def status(self, ctx) -> StageStatus:
        cfg = ctx.cfg
        from vidihand.training import STATE_FILE, latest_checkpoint

        out = decoder_dir(cfg)
        meta = art.read_meta(out)
        total = int((cfg["decoder"].get("train") or {}).get("steps", 0))
        if meta is None:
            return StageStatus("missing", 0, total, str(out))
        try:
            expected = art.stable_hash(self.provenance(cfg))
        except PipelineError as exc:
            return StageStatus("stale", 0, total, str(exc))
        if meta.provenance != expected:
            return StageStatus("stale", 0, total, f"{out} was trained with another config")
        latest = latest_checkpoint(out)
        step = json.loads((latest / STATE_FILE).read_text())["step"] if latest else 0
        state = "complete" if step >= total and (out / RESULT_FILE).exists() else "partial"
        return StageStatus(state, step, total, f"{step} of {total} steps, {out}")

    def run(self, ctx, runtime) -> int:
        cfg = ctx.cfg
        from ray.train import RunConfig, ScalingConfig
        from ray.train.torch import TorchTrainer

        s = dict(cfg.get(self.name) or {})
        out = decoder_dir(cfg)
        provenance = self.provenance(cfg)
        lock = art.ArtifactLock(out, stale_after_s=float(cfg.get("lock_stale_after_s", 120))).acquire()
        try:
            art.open_or_create(out, SCHEMA, VERSION, provenance, force=bool(cfg.get("force", False)))
            runtime.start()
            loop_config = {
                "out_dir": str(out.resolve()),
                "features_root": str((Path(cfg["paths"]["root"]) / "features").resolve()),
                "segments_root": str((Path(cfg["paths"]["root"]) / "segments").resolve()),
                "hand_model_path": str(hand_model_folder(cfg).resolve()),
                "tap": cfg["decoder"]["tap"],
                "decoder": provenance["decoder"],
                "train": train_settings(cfg),
                "config_hash": art.stable_hash(provenance),
                "torch_threads": int(s.get("torch_threads", 1)),
            }
            workers = int(s.get("num_workers", 1))
            trainer = TorchTrainer(
                train_loop,
                train_loop_config=loop_config,
                scaling_config=ScalingConfig(
                    num_workers=workers,
                    use_gpu=bool(s.get("use_gpu", False)),
                    resources_per_worker={"CPU": float(s.get("cpus_per_worker", 1))},
                ),
                run_config=RunConfig(storage_path=str((out / "ray_train").resolve()), name="train"),
            )
            started = time.time()
            try:
                trainer.fit()
            except Exception as exc:  # a worker died or raised: checkpoints up to then are kept
                message = str(exc).strip().splitlines()
                print(
                    f"train_decoder: training failed ({type(exc).__name__}: {message[-1] if message else ''}); "
                    f"rerun the same command to resume from the last checkpoint in {out / 'checkpoints'}",
                    file=sys.stderr,
                )
                return 1
            # Rank 0 left its final numbers beside the checkpoints (Ray Train keeps metrics only
            # with checkpoints, and ours live in the artifact, not in Ray's storage).
            metrics = json.loads((out / LOOP_RESULT).read_text())
            body = {
                "tap": cfg["decoder"]["tap"],
                "steps": metrics["step"],
                "seconds": time.time() - started,
                "world_size": workers,
                "final_losses": metrics["losses"],
                "parameters": metrics["parameters"],
                "provenance": art.stable_hash(provenance),
            }
            art.atomic_write_text(out / RESULT_FILE, json.dumps(body, indent=1))
            write_sweep_summary(decoders_root(cfg), Path(cfg["paths"]["root"]))
            print(
                f"train_decoder: {body['steps']} steps on tap {body['tap']} in {body['seconds']:.0f} s, "
                f"final loss {body['final_losses'].get('loss/total', float('nan')):.4f} -> {out}"
            )
            return 0
        finally:
            lock.release()


def train_loop(config: dict) -> None:
    """Runs on every Ray Train worker."""
    import ray.train
    import ray.train.torch
    import torch
    import torch.distributed as dist
    from tqdm import tqdm

    from vidihand.training import TrainSettings, train_decoder

    torch.set_num_threads(max(1, config["torch_threads"]))
    ctx = ray.train.get_context()
    rank, world = ctx.get_world_rank(), ctx.get_world_size()
    settings = TrainSettings.from_dict(config["train"])
    writer = bar = None
    if rank == 0:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(Path(config["out_dir"]) / "tensorboard"))
        bar = tqdm(total=settings.steps, desc="train_decoder", unit="step", file=sys.stderr, mininterval=1.0)

    def log(step: int, scalars: dict) -> None:
        for key, value in scalars.items():
            writer.add_scalar(key, value, step)
        bar.n = step
        bar.set_postfix(loss=f"{scalars['loss/total']:.4f}")
        bar.refresh()

    def wrap(model):
        if world == 1:
            return model
        return ray.train.torch.prepare_model(
            model, move_to_device=False, parallel_strategy_kwargs={"find_unused_parameters": True}
        )

    result = train_decoder(
        config["out_dir"],
        config["features_root"],
        config["segments_root"],
        config["hand_model_path"],
        config["tap"],
        config["decoder"],
        settings,
        config["config_hash"],
        rank=rank,
        world_size=world,
        device=ray.train.torch.get_device(),
        wrap_model=wrap,
        barrier=(dist.barrier if world > 1 else (lambda: None)),
        log=log,
    )
    if rank == 0:
        writer.close()
        bar.close()
        art.atomic_write_text(Path(config["out_dir"]) / LOOP_RESULT, json.dumps(result))


def write_sweep_summary(root: Path, run_root: Path) -> Path:
    """`decoders/summary.md`: one row per trained tap (and its test metrics when evaluated)."""
    rows = []
    for result_path in sorted(root.glob(f"*/{RESULT_FILE}")):
        body = json.loads(result_path.read_text())
        metrics_path = run_root / "evaluation" / body["tap"] / "metrics.json"
        metrics = json.loads(metrics_path.read_text()) if metrics_path.exists() else {}
        rows.append((body, metrics))
    lines = [
        "# Decoder sweep",
        "",
        "| tap | steps | final loss | F1 | MPJPE-p (mm) | PA-MPJPE-p (mm) | EPE-p (px) |",
        "|---|---|---|---|---|---|---|",
    ]

    def fmt(v, spec=".4g"):
        return "—" if v is None else format(v, spec)

    for body, m in rows:
        lines.append(
            f"| {body['tap']} | {body['steps']} | {fmt(body['final_losses'].get('loss/total'))} | "
            f"{fmt(m.get('f1'))} | {fmt(m.get('mpjpe_p'))} | {fmt(m.get('pa_mpjpe_p'))} | {fmt(m.get('epe_p'))} |"
        )
    path = root / "summary.md"
    art.atomic_write_text(path, "\n".join(lines) + "\n")
    return path


register(TrainDecoderStage())
