"""The run tree: every folder under `paths.root`, every artifact's schema and version, every file name.

Stages never join `paths.root` by hand; they ask a `RunLayout`:

```
{paths.root}/
  segments/                  segment store            (cache_schema/segments.py)
  targets/{skeleton,mesh}/   overlay targets          (same layout as the frames)
  latents/                   latent cache             (cache_schema/latents.py)
  finetune/{phase}/          fine-tuned VACE branch   (checkpoints/, vace.safetensors, result.json)
  features/                  feature cache            (cache_schema/features.py)
  decoders/{tap}/            decoder checkpoint       (checkpoints/, result.json); summary.md
  predictions/{tap}/         predictions hands table  (cache_schema/predictions.py)
  evaluation/{tap}/          metrics.json, report.md, plots, qualitative/ panels, recording.rrd
  model/{tap}/               the trained-model bundle (export): bundle.json, decoder/VACE weights, prompt
  infer/{video}/             inference outputs (infer.output elsewhere): hands.parquet, summary.json, overlay.mp4,
                             qualitative/ panels, recording.rrd
```

A run tree of a sweep may use the upstream folders (segments, targets, latents, finetune,
features) of another tree with the same upstream config: its `upstream.json` names that owner
tree (`UPSTREAM_REF`, written by pipeline/sweep/upstream.py), and `RunLayout.of` then places those
five folders in the owner's tree. A reference object, not a symbolic link, so it works the same
on a disk and on a bucket (docs/sweeps.md).

Each artifact folder also holds the files of `cache_schema/artifact.py` (artifact.json, done/,
runs/, failures.json, .lock, .lock.guard). The folder names and schema versions below are part of the
on-disk contract: changing one is a schema change.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vidihand.conventions import OVERLAY_KINDS

from .storage import Location, location

ARTIFACT_META = "artifact.json"  # every artifact folder's schema, provenance and recorded table stamps
TABLES_KEY = "tables"  # artifact.json extra: {relative path: {sha256, size, mtime_ns}}
REPAIR_KEY = "repair"  # artifact.json extra: the command that rebuilds this artifact


@dataclass(frozen=True)
class ArtifactSchema:
    name: str
    version: int


SEGMENTS = ArtifactSchema("segment_store", 1)
TARGETS = ArtifactSchema("overlay_targets", 1)
LATENTS = ArtifactSchema("latent_cache", 1)
FINETUNE = ArtifactSchema("vace_finetune", 1)
FEATURES = ArtifactSchema("feature_cache", 1)
DECODER = ArtifactSchema("decoder_checkpoint", 1)
PREDICTIONS = ArtifactSchema("predictions", 1)
PREDICTIONS_DIR = "predictions"
# v2: one bundle per tap, `model/{tap}/` (v1 was `model/` itself, so a sweep's second tap collided
# with the first). bundle.json's body did not change: `infer` reads a v1 bundle wherever it lies.
MODEL = ArtifactSchema("model_bundle", 2)
BUNDLE_VERSIONS_READ = (1, 2)
INFER = ArtifactSchema("inference", 1)

# Every schema this project writes: the only artifact folders `force=true` may delete.
KNOWN_SCHEMAS = (SEGMENTS, TARGETS, LATENTS, FINETUNE, FEATURES, DECODER, PREDICTIONS)

# The overlay target kinds (`targets/{kind}/`), also the latent names of their VAE encodings.
TARGET_KINDS = OVERLAY_KINDS

# Files a training artifact (finetune phase, decoder) holds beside its checkpoints.
RESULT_FILE = "result.json"  # the finished run: steps, losses, parameter counts, provenance
LOOP_RESULT = "loop_result.json"  # what rank 0's loop returned, read back by the driver
LOSS_LOG = "losses.jsonl"  # fine-tune: one line per logged step
TENSORBOARD_DIR = "tensorboard"  # decoder: TensorBoard scalars
RAY_TRAIN_DIR = "ray_train"  # Ray Train's own storage (its run name: "train")
SWEEP_SUMMARY = "summary.md"  # decoders/: one row per trained tap

# Evaluation outputs.
METRICS_FILE = "metrics.json"
REPORT_FILE = "report.md"
COMPARISON_FILE = "comparison.json"  # with evaluate.compare: every method's metrics, per-side F1, pairs
COMPARISON_REPORT = "comparison.md"

# Looking at the hands (evaluate and infer alike): qualitative panels, one PNG per chosen frame and a
# contact sheet of them all, under `qualitative/`; the 3D recording for the Rerun viewer.
QUALITATIVE_DIR = "qualitative"
CONTACT_SHEET = "contact_sheet.png"
RECORDING_FILE = "recording.rrd"


def qualitative_panel(folder: str | Path, index: int, segment: str, frame: int) -> Path:
    """One panel's PNG: `qualitative/{index:02d}_{segment, slashes as _}_f{frame:05d}.png`."""
    name = segment.replace("/", "_").replace("\\", "_")
    return location(folder) / QUALITATIVE_DIR / f"{index:02d}_{name}_f{frame:05d}.png"


# The model bundle (`model/{tap}/`, written by `export`, read by `infer`): one JSON and the files it
# lists with their SHA-256. The prompt embedding travels with it so that features reproduce.
BUNDLE_FILE = "bundle.json"
BUNDLE_DECODER = "decoder.safetensors"
BUNDLE_VACE = "vace.safetensors"  # only when the features were extracted with a fine-tuned VACE branch
BUNDLE_PROMPT = "prompt_embedding.safetensors"

# Inference outputs, one folder per input video under the output folder.
INFER_HANDS = "hands.parquet"
INFER_SUMMARY = "summary.json"
INFER_OVERLAY = "overlay.mp4"
INFER_WINDOWS = "windows"  # per-window partial results (resume), merged into hands.parquet
INFER_SKIPPED = "skipped.json"  # in the output folder: the input folders' entries that are not videos
INFER_CHUNKS = "chunks"  # one record per finished chunk of windows (resume per chunk)


def infer_video(output: str | Path, video: str) -> Path:
    """The folder of one input video's inference outputs."""
    return location(output) / video


def infer_window(output: str | Path, video: str, start: int) -> Path:
    """One window's partial rows (frames start .. start + T - 1 of the original video)."""
    return infer_video(output, video) / INFER_WINDOWS / f"{start:07d}.parquet"


def infer_chunk(output: str | Path, video: str, start: int) -> Path:
    """The record of one finished chunk (windows from model frame `start` on): its windows and frame times."""
    return infer_video(output, video) / INFER_CHUNKS / f"{start:07d}.json"


def infer_window_features(output: str | Path, video: str, start: int) -> Path:
    """One window's features as the cache would store them (only with `infer.keep_features=true`)."""
    return infer_video(output, video) / INFER_WINDOWS / f"{start:07d}.features.npy"


def target_kind(targets_root: str | Path, kind: str) -> Path:
    """The overlay frames of one kind (`skeleton` or `mesh`), laid out like the segment store."""
    return location(targets_root) / kind


UPSTREAM_REF = "upstream.json"  # {"owner": the tree whose upstream folders this tree uses}
UPSTREAM_FOLDERS = ("segments", "targets", "latents", "finetune", "features")

_OWNERS: dict[str, Location | None] = {}  # object-store roots: their reference, read once per process


def _owner_text(root: Location, owner: Location) -> str:
    """The owner as the reference names it: its folder name when it is the tree's sibling (the
    sweeps' trees all lie under `paths.runs`, so moving that folder or prefix keeps the reference
    true), else its full location."""
    if owner.parent == root.parent:
        return owner.name
    return str(owner.resolve())


def upstream_owner(root: Location) -> Location | None:
    """The tree whose upstream folders `root` uses (its `upstream.json`), or None: its own.

    On an object store the answer is kept for the process (one GET per root, not one per
    `RunLayout.of`); a sweep writes the reference before any job of the tree starts, through
    `write_upstream_owner`, which updates it. On a disk it is read each time (a stat)."""
    root = location(root)
    remote = not isinstance(root, Path)
    if remote and str(root) in _OWNERS:
        return _OWNERS[str(root)]
    ref = root / UPSTREAM_REF
    owner = None
    if ref.is_file():
        try:
            text = str(json.loads(ref.read_text())["owner"])
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(
                f"{ref}: not an upstream reference ({type(exc).__name__}); it must be "
                '{"owner": "<run tree>"}, as a sweep writes it; delete it to give the tree its own upstream'
            ) from None
        owner = location(text) if ("/" in text or "://" in text) else root.parent / text
    if remote:
        _OWNERS[str(root)] = owner
    return owner


def write_upstream_owner(root: Location, owner: Location) -> None:
    """Make `root` use the upstream folders of `owner` (its `upstream.json`)."""
    root, owner = location(root), location(owner)
    root.mkdir(parents=True, exist_ok=True)
    (root / UPSTREAM_REF).write_text(json.dumps({"owner": _owner_text(root, owner)}, sort_keys=True) + "\n")
    if not isinstance(root, Path):
        _OWNERS[str(root)] = owner


@dataclass(frozen=True)
class RunLayout:
    """Paths of one run tree (`paths.root`); pure path arithmetic, nothing is created.

    `root` is a `Location` (cache_schema/storage): a `Path` for a local or mounted root, so
    every stage's file calls there are those of before, or an `ObjectPath` for `s3://`, `gs://`,
    `az://` (never `Path("s3://…")`, which would be a folder named "s3:"). Both join with `/` and
    have `name`, `parent` and `str`, so the properties below serve either."""

    root: Location
    owner: Location | None = None  # the tree whose upstream folders this one uses (UPSTREAM_REF)

    @classmethod
    def of(cls, cfg: dict[str, Any]) -> RunLayout:
        return cls.at(str(cfg["paths"]["root"]))

    @classmethod
    def at(cls, root: str | Location) -> RunLayout:
        """The layout of the run tree at `root`, following its upstream reference if it has one."""
        root = location(root)
        return cls(root, upstream_owner(root))

    @property
    def upstream_root(self) -> Location:
        """Where the upstream folders (UPSTREAM_FOLDERS) lie: the owner's tree, or this one."""
        return self.owner if self.owner is not None else self.root

    # -- data artifacts --------------------------------------------------------------
    @property
    def segments(self) -> Path:
        return self.upstream_root / "segments"

    @property
    def targets(self) -> Path:
        return self.upstream_root / "targets"

    def target_kind(self, kind: str) -> Path:
        return target_kind(self.targets, kind)

    @property
    def latents(self) -> Path:
        return self.upstream_root / "latents"

    @property
    def features(self) -> Path:
        return self.upstream_root / "features"

    # -- training artifacts ----------------------------------------------------------
    @property
    def finetune(self) -> Path:
        return self.upstream_root / "finetune"

    def finetune_phase(self, phase: str) -> Path:
        return self.finetune / phase

    @property
    def decoders(self) -> Path:
        return self.root / "decoders"

    def decoder(self, tap: str) -> Path:
        return self.decoders / tap

    # -- results ---------------------------------------------------------------------
    def predictions(self, tap: str) -> Path:
        return self.root / PREDICTIONS_DIR / tap

    def evaluation(self, tap: str) -> Path:
        return self.root / "evaluation" / tap

    # -- the trained-model bundle and inference ------------------------------------------
    @property
    def models(self) -> Path:
        return self.root / "model"

    def model(self, tap: str) -> Path:
        """The bundle of the decoder trained on `tap` (one per tap, as `decoders/{tap}/`)."""
        return self.models / tap

    @property
    def infer(self) -> Path:
        return self.root / "infer"
