"""`export`: a finished run → the trained-model bundle `model/{tap}/` that `infer` loads.

The bundle is everything inference needs to reproduce this run's features and predictions on
new videos, and nothing that points back into the run tree; its folder format (file names, how
they are put in place, the checks a reader makes) is cache_schema/bundle.py's.

`bundle.json` holds the backbone identity (content hashes of its weights, never a path), the
tap, the sampler and its schedule, the preprocessing and segment length of the training data,
the decoder config, the hand-model conventions and hash, and the training provenance. Everything
is read from the upstream artifacts' `artifact.json` and files (no other stage is imported).
"""

from __future__ import annotations

import json

from cache_schema import artifact as art
from cache_schema import features as feat
from cache_schema import layout
from cache_schema.bundle import write_bundle
from cache_schema.checkpoints import MODEL_FILE
from cache_schema.storage import location
from pipeline.context import RunContext
from pipeline.stage import PipelineError, Stage, StageStatus, register
from stages.common import final_vace_checkpoint, stage_group
from vidihand import conventions as conv


def conventions_record() -> dict:
    """The hand-model side conventions a bundle's outputs follow (vidihand/conventions.py)."""
    return {
        "camera": "OpenCV: x right, y down, z forward; metres",
        "sides": list(conv.SIDES),
        "slot_order": "slot 0 = left, slot 1 = right",
        "joint_order": "OpenPose (21: wrist, thumb 1-4, index 1-4, middle 1-4, ring 1-4, pinky 1-4)",
        "mano_to_openpose": list(conv.MANO_TO_OPENPOSE),
        "tip_vertex_ids": list(conv.TIP_VERTEX_IDS),
        "pose": "15 joint rotations relative to the flat hand (flat_hand_mean=True; no PCA), 3x3 row-major",
        "num_joints": conv.NUM_JOINTS,
        "num_vertices": conv.NUM_VERTICES,
    }


def _training_part(segments_inputs: dict, wanted: str | None) -> tuple[str, dict]:
    """The segment length and preprocessing inference must use: the training data's.

    A composed dataset whose parts disagree needs `export.dataset_part` to pick one."""
    parts = segments_inputs.get("parts") or {}
    if not parts:
        raise PipelineError(
            "the segment store records no dataset part; rebuild it: python -m pipeline run stage=decode"
        )
    if wanted:
        if wanted not in parts:
            raise PipelineError(f"export.dataset_part={wanted!r} is not one of the run's datasets {sorted(parts)}")
        return wanted, parts[wanted]
    shapes = {json.dumps([p["segment"], p["preprocess"]], sort_keys=True) for p in parts.values()}
    if len(shapes) > 1:
        raise PipelineError(
            f"the run's datasets {sorted(parts)} differ in segment length or preprocessing; "
            "name the one inference should follow: export.dataset_part=NAME"
        )
    name = sorted(parts)[0]
    return name, parts[name]


class ExportStage(Stage):
    object_store = True  # its files go through cache_schema/storage/ (docs/object_storage.md)
    name = "export"
    upstream = ("train_decoder", "extract")
    description = "write the trained-model bundle model/{tap}/ (decoder, VACE branch, bundle.json) that infer loads"

    def _sources(self, ctx: RunContext) -> dict:
        """What the bundle is made of, read from the upstream artifacts (once per run)."""
        return ctx.once(("export_sources",), lambda: self._read_sources(ctx))

    def _read_sources(self, ctx: RunContext) -> dict:
        from vidihand.training.checkpoint import latest_checkpoint

        cfg, lay = ctx.cfg, ctx.layout
        tap = cfg["decoder"]["tap"]
        ddir = lay.decoder(tap)
        dmeta, fmeta, smeta = art.read_meta(ddir), art.read_meta(lay.features), art.read_meta(lay.segments)
        checkpoint = latest_checkpoint(ddir)
        if dmeta is None or checkpoint is None or fmeta is None or smeta is None:
            missing = [n for n, m in (("decoder", checkpoint), ("features", fmeta), ("segments", smeta)) if m is None]
            raise PipelineError(
                f"export needs a trained decoder and its feature cache; missing: {', '.join(missing)} "
                f"(under {lay.root}). Build them: python -m pipeline run stage=train_decoder"
            )
        backbone = fmeta.provenance_inputs["backbone"]
        vace_sha = backbone.get("vace_checkpoint_sha256")
        vace = None
        if vace_sha:
            candidates = [(cfg.get("extract") or {}).get("vace_checkpoint"), cfg["backbone"].get("vace_checkpoint")]
            if (cfg.get("finetune") or {}).get("phases"):
                candidates.append(final_vace_checkpoint(cfg))
            vace = next(
                (
                    location(c)
                    for c in candidates
                    if c and location(c).exists() and art.file_sha256(location(c)) == vace_sha
                ),
                None,
            )
            if vace is None:
                raise PipelineError(
                    f"the features in {lay.features} were extracted with a VACE checkpoint of SHA-256 "
                    f"{vace_sha[:16]}, and no configured file (finetune result, extract.vace_checkpoint) has it; "
                    "point extract.vace_checkpoint at that file"
                )
        wanted = stage_group(cfg, "export", ("dataset_part",))["dataset_part"]  # conf/stages/export.yaml
        part_name, part = _training_part(smeta.provenance_inputs, wanted)
        result_file = ddir / layout.RESULT_FILE
        result = json.loads(result_file.read_text()) if result_file.exists() else {}
        return {
            "tap": tap,
            "checkpoint": checkpoint / MODEL_FILE,
            "checkpoint_sha256": art.file_sha256(checkpoint / MODEL_FILE),
            "decoder_inputs": dmeta.provenance_inputs,
            "decoder_provenance": dmeta.provenance,
            "features_inputs": fmeta.provenance_inputs,
            "features_provenance": fmeta.provenance,
            "segments_provenance": smeta.provenance,
            "vace": vace,
            "prompt": lay.features / feat.PROMPT,
            "part_name": part_name,
            "part": part,
            "result": result,
        }

    def provenance(self, ctx: RunContext) -> dict:
        src = self._sources(ctx)
        return {
            "schema": layout.MODEL.name,
            "version": layout.MODEL.version,
            "decoder": src["decoder_provenance"],
            "checkpoint_sha256": src["checkpoint_sha256"],
            "features": src["features_provenance"],
            "dataset_part": src["part_name"],
        }

    def status(self, ctx: RunContext) -> StageStatus:
        out = ctx.layout.model(ctx.cfg["decoder"]["tap"])
        try:
            expected = art.stable_hash(self.provenance(ctx))
        except PipelineError as exc:
            return StageStatus("missing", 0, 1, str(exc))
        meta = art.read_meta(out)
        if meta is None or not (out / layout.BUNDLE_FILE).exists():
            return StageStatus("missing", 0, 1, str(out))
        if meta.provenance != expected:
            return StageStatus("stale", 0, 1, f"{out}: the decoder or features changed since it was exported")
        return StageStatus("complete", 1, 1, str(out))

    def run(self, ctx: RunContext, runtime) -> int:
        src = self._sources(ctx)
        out = ctx.layout.model(ctx.cfg["decoder"]["tap"])
        lock = art.ArtifactLock(out, stale_after_s=ctx.lock_stale_after_s).acquire()
        try:
            art.open_or_create(out, layout.MODEL.name, layout.MODEL.version, self.provenance(ctx), force=ctx.force)
            files = write_bundle(out, bundle_body(src), src["checkpoint"], src["prompt"], src["vace"])
        finally:
            lock.release()
            ctx.forget()
        print(f"export: model bundle ({', '.join(sorted(files))}) -> {out}")
        return 0


def bundle_body(src: dict) -> dict:
    """What bundle.json says beside its schema, version and files (cache_schema/bundle.py): plain values."""
    features = src["features_inputs"]
    decoder = src["decoder_inputs"]
    result = src["result"]
    return {
        "backbone": features["backbone"],  # identity: configs + weight hashes (+ the VACE file's hash)
        "tap": src["tap"],
        "sampler": features["sampler"],  # settings + the exact sigma schedule
        "features_dtype": features.get("dtype"),
        "segment": dict(src["part"]["segment"]),  # the window length inference uses
        "preprocess": dict(src["part"]["preprocess"]),
        "decoder": decoder["decoder"],
        "hand_model_sha256": decoder.get("hand_model_sha256"),
        "conventions": conventions_record(),
        "training": {
            "dataset": src["part_name"],
            "source": src["part"].get("source"),
            "train": decoder.get("train"),
            "steps": result.get("steps"),
            "decoder_provenance": src["decoder_provenance"],
            "features_provenance": src["features_provenance"],
            "segments_provenance": src["segments_provenance"],
        },
    }


register(ExportStage())
