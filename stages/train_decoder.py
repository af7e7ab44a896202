"""`train_decoder`: feature cache → decoder checkpoint, on Ray Train (TorchTrainer + DDP).

One output folder per tap, `decoders/{tap}/`, so a Hydra multirun over `decoder.tap` trains one
decoder per tap from one cache; after each run `decoders/summary.md` tabulates every tap
trained so far. A killed run resumes from its last checkpoint, same step count, same data
position (vidihand/decoder/training.py). Every rank writes nothing but rank 0's checkpoints and
TensorBoard scalars. The Ray Train skeleton is pipeline/trained.py's.
"""

from __future__ import annotations

import json
from pathlib import Path

from cache_schema import artifact as art
from cache_schema import features as feat
from cache_schema.layout import DECODER, RESULT_FILE, TENSORBOARD_DIR, RunLayout
from cache_schema.storage import stage_tree
from pipeline.context import RunContext
from pipeline.decoder_summary import write_sweep_summary
from pipeline.identity import hand_model_hash
from pipeline.resources import fit_workers, worker_range
from pipeline.stage import PipelineError, StageStatus, register
from pipeline.trained import TensorBoardLog, TrainedStage, TrainingJob, TrainWorker
from stages.common import (
    hand_model_folder,
    hand_model_source,
    node_cache_settings,
    schedule_problems,
    split_problems,
    tap_names,
    unknown_datasets,
)
from vidihand.training.settings import CADENCE_ONLY


def _switch_defaults() -> tuple[dict, dict]:
    """The library's defaults of MODEL_SWITCHES (DecoderConfig) and LOSS_SWITCHES (LossConfig): at
    these the switches are left out of the provenance (vidihand/decoder/switches.py says why)."""
    import dataclasses

    from vidihand.decoder.config import DecoderConfig
    from vidihand.decoder.losses import LossConfig
    from vidihand.decoder.switches import LOSS_SWITCHES, MODEL_SWITCHES

    model = {f.name: f.default for f in dataclasses.fields(DecoderConfig) if f.name in MODEL_SWITCHES}
    losses = {f.name: f.default for f in dataclasses.fields(LossConfig) if f.name in LOSS_SWITCHES}
    return model, {**losses, "disable": []}  # `disable` is LossConfig.from_dict's shorthand: nothing disabled


def _without_defaults(values: dict, defaults: dict) -> dict:
    return {k: v for k, v in values.items() if not (k in defaults and v == defaults[k])}


def decoder_dir(cfg: dict) -> Path:
    return RunLayout.of(cfg).decoder(cfg["decoder"]["tap"])


def decoder_config(cfg: dict, channels: int) -> dict:
    """The DecoderConfig dict: preset + overrides, input width from the cache."""
    return {
        "preset": cfg["decoder"].get("preset", "tiny"),
        **_without_defaults(dict(cfg["decoder"].get("model") or {}), _switch_defaults()[0]),
        "in_channels": int(channels),
    }


def train_settings(cfg: dict) -> dict:
    """decoder.train, with a composed dataset's `sampling_weights` when none are given (and the loss
    switches at their defaults left out, as in `decoder_config`)."""
    train = dict(cfg["decoder"].get("train") or {})
    train["losses"] = _without_defaults(dict(train.get("losses") or {}), _switch_defaults()[1])
    if train.get("dataset_weights") is None and cfg["dataset"].get("sampling_weights"):
        train["dataset_weights"] = dict(cfg["dataset"]["sampling_weights"])
    return train


def feature_channels(features_root: Path) -> int:
    try:
        return int(feat.FeatureCache(features_root).attrs()["channels"])
    except Exception:
        raise PipelineError(f"{features_root}: no feature cache; run python -m pipeline run stage=extract") from None


class TrainDecoderStage(TrainedStage):
    object_store = True  # its data files go through cache_schema/storage/ (docs/object_storage.md)
    name = "train_decoder"
    upstream = ("extract",)
    description = "train the dual-branch hand decoder on one cached tap"
    progress_key = "loss/total"

    def config_problems(self, ctx: RunContext, running: frozenset[str]) -> list[str]:
        """A tap the schedule does not reach, or that the job's `extract` will not cache (nor has
        cached), and dataset weights naming datasets the features will not hold: known before
        `decode` runs."""
        cfg = ctx.cfg
        tap = cfg["decoder"]["tap"]
        found = schedule_problems(cfg, f"decoder.tap={tap}", [tap])
        if not found and "extract" in running and tap not in tap_names(cfg):
            froot = RunLayout.of(cfg).features
            cached = feat.FeatureCache(froot).taps() if art.read_meta(froot) is not None else []
            if tap not in cached:
                found.append(
                    f"decoder.tap={tap} is neither among the taps extract will cache ({tap_names(cfg)}) nor in "
                    f"the feature cache; add it: extract.taps=[{','.join([*tap_names(cfg), tap])}]"
                )
        weights = sorted(train_settings(cfg).get("dataset_weights") or {})
        extracted = (cfg.get("extract") or {}).get("datasets")
        problem = unknown_datasets("decoder.train.dataset_weights", weights, cfg, within=extracted)
        if problem:
            found.append(problem + ", or pass decoder.train.dataset_weights=null")
        else:
            split = str(train_settings(cfg).get("split", "train"))
            found += split_problems("decoder.train.dataset_weights", weights, split, cfg)
        return found

    def provenance(self, ctx: RunContext) -> dict:
        cfg = ctx.cfg
        froot = RunLayout.of(cfg).features
        fmeta = art.read_meta(froot)
        tap = cfg["decoder"]["tap"]
        if fmeta is not None and tap not in feat.FeatureCache(froot).taps():
            raise PipelineError(
                f"decoder.tap={tap} is not in the feature cache (taps: {feat.FeatureCache(froot).taps()}); "
                f"add it: python -m pipeline run stage=extract extract.taps=[...,{tap}]"
            )
        return {
            "schema": DECODER.name,
            "version": DECODER.version,
            "features": fmeta.provenance if fmeta else None,
            "tap": tap,
            "decoder": decoder_config(cfg, feature_channels(froot)) if fmeta else None,
            "train": {k: v for k, v in train_settings(cfg).items() if k not in CADENCE_ONLY},
            "hand_model_sha256": hand_model_hash(hand_model_folder(cfg)),
            # An elastic range by its maximum, the size it is planned for (a fixed count as it always was).
            "world_size": worker_range(self.settings(ctx).get("num_workers", 1))[1],
        }

    def status(self, ctx: RunContext) -> StageStatus:
        cfg = ctx.cfg
        total = int((cfg["decoder"].get("train") or {}).get("steps", 0))
        return self.training_status(decoder_dir(cfg), total, lambda: self.provenance(ctx), stale_on_error=True)

    def run(self, ctx: RunContext, runtime) -> int:
        cfg = ctx.cfg
        s = self.settings(ctx)
        layout = RunLayout.of(cfg)
        provenance = self.provenance(ctx)
        job = TrainingJob(
            out=decoder_dir(cfg),
            schema=DECODER,
            provenance=provenance,
            loop_config={
                "features_root": str(layout.features.resolve()),
                "segments_root": str(layout.segments.resolve()),
                "hand_model_path": hand_model_source(cfg),
                "tap": cfg["decoder"]["tap"],
                "decoder": provenance["decoder"],
                "train": train_settings(cfg),
                "node_cache": node_cache_settings(cfg),  # not provenance: the batches are the same
            },
            num_workers=fit_workers(s.get("num_workers", 1)),
            use_gpu=bool(s.get("use_gpu", False)),
            resources_per_worker={"CPU": float(s.get("cpus_per_worker", 1))},
            torch_threads=int(s.get("torch_threads", 1)),
            label=self.name,
        )
        return self.train(ctx, runtime, job)

    # ----------------------------------------------------------------- on each worker

    def loop_settings(self, config: dict):
        from vidihand.decoder.training import TrainSettings

        return TrainSettings.from_dict(config["train"])

    def scalar_log(self, out_dir: Path) -> TensorBoardLog:
        return TensorBoardLog(out_dir / TENSORBOARD_DIR)

    def worker_loop(self, config: dict, settings, worker: TrainWorker) -> dict:
        from vidihand.decoder.training import train_decoder

        def wrap(model):
            if worker.world_size == 1:
                return model
            import ray.train.torch

            return ray.train.torch.prepare_model(
                model, move_to_device=False, parallel_strategy_kwargs={"find_unused_parameters": True}
            )

        return train_decoder(
            worker.out_dir,
            config["features_root"],
            config["segments_root"],
            stage_tree(config["hand_model_path"]),  # a bucket's MANO pair: this node's copy, checked by ETag
            config["tap"],
            config["decoder"],
            settings,
            worker.config_hash,
            rank=worker.rank,
            world_size=worker.world_size,
            device=worker.device,
            wrap_model=wrap,
            barrier=worker.barrier,
            log=worker.log,
            after_checkpoint=worker.after_checkpoint,
            node_cache=config.get("node_cache"),
            elastic_sizes=worker.elastic_sizes,
        )

    # ----------------------------------------------------------------- on the driver

    def publish(self, ctx: RunContext, job: TrainingJob, loop: dict, seconds: float) -> None:
        cfg = ctx.cfg
        body = {
            "tap": cfg["decoder"]["tap"],
            "steps": loop["step"],
            "seconds": seconds,
            "world_size": loop["world_size"],  # the last attempt's (an elastic fit may end on fewer)
            "final_losses": loop["losses"],
            "parameters": loop["parameters"],
            "datasets_drawn": loop.get("drawn"),  # {dataset: segments} the decoder trained on
            "provenance": job.config_hash,
        }
        art.atomic_write_text(job.out / RESULT_FILE, json.dumps(body, indent=1))
        write_sweep_summary(RunLayout.of(cfg))
        print(
            f"train_decoder: {body['steps']} steps on tap {body['tap']} in {body['seconds']:.0f} s, "
            f"final loss {body['final_losses'].get('loss/total', float('nan')):.4f} -> {job.out}"
        )


register(TrainDecoderStage())
