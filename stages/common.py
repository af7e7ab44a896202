"""Small pieces several stages share: the hand-model folder and its identity, the prompt
embedding, and how the fine-tune curriculum is configured (which `encode`, `finetune` and
`extract` all read)."""

from __future__ import annotations

import importlib
import inspect
import os
import shutil
import tempfile
from pathlib import Path

from cache_schema.checkpoints import VACE_FILE
from cache_schema.layout import RunLayout
from cache_schema.storage import locate, location, on_object_store, stage_tree, staged_output
from pipeline.settings import dataset_parts
from pipeline.stage import PipelineError
from vidihand.conventions import MANO_FILE_NAMES, WAN_NUM_LAYERS


def hand_model_folder(cfg: dict) -> Path:
    """The folder holding MANO_RIGHT.pkl / MANO_LEFT.pkl for this config.

    `hand_model=synthetic` writes the synthetic pair on first use (atomically: into a temp
    folder, then renamed, so concurrent runs never see half a pair); `hand_model=mano` must
    point at the official files.
    """
    hm = cfg["hand_model"]
    if on_object_store(hm["path"]):
        return _staged_hand_model(hm)
    folder = Path(hm["path"])
    if hm.get("kind") == "synthetic" and not all((folder / f).exists() for f in MANO_FILE_NAMES):
        from vidihand.hands.synthetic import write_synthetic_mano

        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".hand_model-", dir=folder.parent))
        write_synthetic_mano(tmp, seed=int(hm.get("seed", 0)))
        try:
            os.replace(tmp, folder)
        except OSError:  # another run got there first, or a partial folder exists
            if not all((folder / f).exists() for f in MANO_FILE_NAMES):
                folder.mkdir(parents=True, exist_ok=True)
                for f in MANO_FILE_NAMES:
                    os.replace(tmp / f, folder / f)
            shutil.rmtree(tmp, ignore_errors=True)
    missing = [f for f in MANO_FILE_NAMES if not (folder / f).exists()]
    if missing:
        raise PipelineError(
            f"hand_model.path={folder}: missing {missing}. Download the MANO model files (mano.is.tue.mpg.de) "
            "and point hand_model.path at the folder holding MANO_RIGHT.pkl and MANO_LEFT.pkl"
        )
    return folder


def hand_model_source(cfg: dict) -> str:
    """What a worker is sent to find the MANO pair (`hand_model_folder` checks it, and writes the
    synthetic pair, on the driver): the folder on a local root, the object-store URL otherwise, which
    each worker stages on its own node (`storage.stage_tree`): the driver's scratch is not theirs."""
    folder = hand_model_folder(cfg)
    hm = cfg["hand_model"]
    return str(location(hm["path"])) if on_object_store(hm["path"]) else str(folder.resolve())


_STAGED_HAND_MODELS: dict[str, str] = {}


def hand_model_here(source: str | None) -> str | None:
    """Worker side: the MANO pair's folder on this node, from what `hand_model_source` sent: the
    folder itself on a local root; on an object store the URL's node-local copy
    (`storage.stage_tree`: staged once per node, reused by later runs while both objects keep their
    ETags, one replaced since fetched again; the driver's scratch is not this node's), looked up once
    per process rather than once per segment."""
    if source is None or not on_object_store(source):
        return source
    if source not in _STAGED_HAND_MODELS:
        _STAGED_HAND_MODELS[source] = str(stage_tree(source))
    return _STAGED_HAND_MODELS[source]


def _staged_hand_model(hm: dict) -> Path:
    """`hand_model.path` on an object store (`hand_model=synthetic` under an `s3://` root): the MANO
    pair is read (and, for the synthetic pair, written once) there, and used from a node-local copy
    (`storage.stage_tree`, checked against the objects' ETags), since the MANO loader reads files.
    The synthetic pair is a pure function of its seed, so two runs that write it at once write the
    same bytes."""
    remote = location(hm["path"])
    if hm.get("kind") == "synthetic" and not all((remote / f).is_file() for f in MANO_FILE_NAMES):
        from vidihand.hands.synthetic import write_synthetic_mano

        with staged_output(remote) as tmp:
            write_synthetic_mano(tmp, seed=int(hm.get("seed", 0)))
    missing = [f for f in MANO_FILE_NAMES if not (remote / f).is_file()]
    if missing:
        raise PipelineError(
            f"hand_model.path={remote}: missing {missing}. Upload the MANO model files (mano.is.tue.mpg.de) "
            "there, or point hand_model.path at a folder holding MANO_RIGHT.pkl and MANO_LEFT.pkl"
        )
    return stage_tree(remote)


def ensure_prompt_embedding(backbone_cfg: dict, path: Path) -> Path:
    """The fixed prompt embedding, computed once and stored at `path` (fine-tuning and
    extraction must condition on the same one): a seeded tensor for `backbone=tiny`, the
    folder's umT5 encoding of `backbone.prompt` for a real model."""
    path = location(path)
    if path.exists():
        return path
    from safetensors.torch import save

    from vidihand.backbone import build_backbone, encode_prompt, prompt_embeddings

    bb = {k: v for k, v in backbone_cfg.items() if k not in ("sampler", "default_taps")} | {"vace_checkpoint": None}
    if bb.get("source") == "tiny":
        embeds = prompt_embeddings(bb, build_backbone(bb))
    else:
        embeds = encode_prompt(bb["path"], bb.get("prompt", ""))
    storage, key = locate(path)  # the bytes `save_file` writes: a file renamed in, or one PUT
    storage.put(key, save({"prompt_embeds": embeds.float().contiguous()}))
    return path


def source_dataset_name(dataset_cfg: dict) -> str | None:
    """The name one dataset's source gives its segments (the segment store's `dataset` column),
    from the config alone: `kwargs.dataset` where the config passes one, else the source class's
    own (its `dataset` attribute or keyword default); None when neither says."""
    kwargs = dataset_cfg.get("kwargs") or {}
    if isinstance(kwargs.get("dataset"), str):
        return kwargs["dataset"]
    module, _, attr = str(dataset_cfg.get("source") or "").partition(":")
    try:
        cls = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError, ValueError):
        return None  # decode names a source it cannot import; this check has nothing to say
    if isinstance(getattr(cls, "dataset", None), str):
        return cls.dataset
    param = inspect.signature(cls).parameters.get("dataset")
    return param.default if param is not None and isinstance(param.default, str) else None


def run_dataset_names(cfg: dict) -> set[str] | None:
    """The dataset names this run's segment store will hold (every part of a composed dataset), or
    None when one of them cannot be told from the config (checks against them are then skipped)."""
    parts = dataset_parts(cfg)
    names = {source_dataset_name(part) for _, _, part in parts}
    return None if None in names or not parts else names


def unknown_datasets(
    key: str, wanted, cfg: dict, within: list | None = None, within_key: str = "extract.datasets"
) -> str | None:
    """A problem line when `wanted` (the value of `key`: dataset names) names a dataset this run
    will not hold; `within` (the value of `within_key`) narrows what it holds. None when all are held."""
    names = run_dataset_names(cfg)
    if not wanted or names is None:
        return None
    have = names if not within else names & set(within)
    absent = sorted(set(wanted) - have)
    if not absent:
        return None
    holds = f"dataset={cfg['dataset'].get('name')} gives {sorted(names)}"
    if within:
        holds += f", of which {within_key} keeps {sorted(have)}"
    return f"{key} names {absent}, which this run will not hold ({holds}); name only datasets it holds"


def _only_split(dataset_cfg: dict) -> str | None:
    """The one split a dataset's source gives every segment, where its config fixes it (EgoDex:
    `train`; HOI4D by default and your own footage: `test`); None where it gives several (ARCTIC,
    HOT3D, HOI4D with `split=seeded`) or the config does not say."""
    split = (dataset_cfg.get("kwargs") or {}).get("split")
    return split if split in ("train", "test") else None


def split_problems(key: str, wanted, split: str, cfg: dict) -> list[str]:
    """A problem line per dataset named in `wanted` (the value of `key`) that cannot give a segment
    of `split`, because its source puts every segment in the other split: a role the dataset does
    not play (HOI4D, held out, in a training phase; EgoDex, train-only, among the test sets)."""
    ds = cfg.get("dataset") or {}
    parts = ds.get("parts") or {ds.get("name", ""): ds}
    found = []
    for name in sorted(set(wanted or [])):
        prefix = f"dataset.parts.{name}" if ds.get("parts") else "dataset"
        part = next((p for n, p in parts.items() if n == name or source_dataset_name(p) == name), None)
        only = _only_split(part) if isinstance(part, dict) else None
        if only is not None and only != split:
            found.append(
                f"{key} names {name}, whose segments are all {only} ({prefix}.kwargs.split={only}), so it has none "
                f"of split {split!r}; leave {name} out of {key}"
            )
    return found


def sampler_settings(cfg: dict) -> dict:
    """The sampling schedule: the backbone group's, with any non-null `extract.sampler` value on top."""
    chosen = dict(cfg["backbone"].get("sampler") or {})
    chosen.update({k: v for k, v in ((cfg.get("extract") or {}).get("sampler") or {}).items() if v is not None})
    return chosen


def tap_names(cfg: dict) -> list:
    return list((cfg.get("extract") or {}).get("taps") or cfg["backbone"].get("default_taps") or [])


def schedule_problems(cfg: dict, setting: str, taps: list) -> list[str]:
    """Why `taps` (the value of `setting`, as `key=value`) cannot be captured with this run's
    sampling schedule, if they cannot."""
    from vidihand.backbone import SamplerSettings, parse_taps

    try:
        num_steps = SamplerSettings.from_dict(sampler_settings(cfg)).num_steps
    except (ValueError, TypeError) as exc:
        return [f"backbone.sampler / extract.sampler: {exc}"]
    try:
        parse_taps(taps, WAN_NUM_LAYERS, num_steps)
    except ValueError as exc:
        explicit = ((cfg.get("extract") or {}).get("sampler") or {}).get("num_steps")
        steps_key = "extract.sampler.num_steps" if explicit is not None else "backbone.sampler.num_steps"
        return [
            f"{setting}: {exc} ({steps_key}={num_steps}); name taps of this schedule (this backbone's "
            f"default: {cfg['backbone'].get('default_taps')}), or pick the backbone they belong to "
            "(s34 is the paper's step of 50: backbone=wan2_1_vace_1_3b)"
        ]
    return []


def finetune_enabled(cfg: dict) -> bool:
    return bool((cfg.get("finetune") or {}).get("enabled", False))


def finetune_phases(cfg: dict) -> list[str]:
    """The curriculum's phases in order (`finetune.order`), each with its config under `finetune.phases`."""
    s = cfg.get("finetune") or {}
    order = list(s.get("order") or [])
    missing = [p for p in order if p not in (s.get("phases") or {})]
    if missing:
        raise PipelineError(
            f"finetune.order names phase(s) {missing} without a config under finetune.phases "
            f"(have: {sorted(s.get('phases') or {})})"
        )
    return order


def final_vace_checkpoint(cfg: dict) -> Path | None:
    """The VACE branch the finished curriculum leaves (the last phase's), or None without phases."""
    names = finetune_phases(cfg)
    return RunLayout.of(cfg).finetune_phase(names[-1]) / VACE_FILE if names else None


_FACES: dict[str, dict] = {}


def segment_overlays(
    store, segment_id: str, grid: str, row: int, kinds, hand_model: str, alpha: float, frames=None
) -> dict:
    """{kind: [T, H, W, 3] uint8}: the overlay targets of one segment of a segment store, drawn in
    memory from its frames (read from the store unless given) and ground truth. `render` stores them; `encode` with
    `encode.targets=render` encodes them straight away (the same function: the same pixels)."""
    from cache_schema.segments import overlay_hands
    from vidihand.hands.render import overlay_targets

    frames = store.read_segment(grid, row) if frames is None else frames
    camera = store.camera(segment_id)
    hands = overlay_hands(store.hands_for(segment_id))
    faces = None
    if "mesh" in kinds:
        if hand_model not in _FACES:  # loaded once per worker process
            from vidihand.hands.mano import load_hand_models

            _FACES[hand_model] = {side: m.faces for side, m in load_hand_models(hand_model).items()}
        faces = _FACES[hand_model]
    K = (camera["fx"], camera["fy"], camera["cx"], camera["cy"])
    return overlay_targets(frames, hands, K, camera["width"], camera["height"], list(kinds), faces, alpha)


def looking_settings(settings: dict, stage: str) -> dict:
    """`{stage}.qualitative` and `{stage}.recording`, parsed: {count, frames, cell_height, recording}.

    `frames` stays as given (evaluate: SEGMENT:FRAME strings, infer: frame numbers); a malformed
    value is a PipelineError naming the key (exit 2).
    """
    from pipeline.context import parse_bool

    q = settings.get("qualitative") or {}
    if not isinstance(q, dict):
        raise PipelineError(f"{stage}.qualitative must hold count, frames and cell_height, got {q!r}")
    count, cell = q.get("count", 0), q.get("cell_height", 240)
    for key, value, low, high in (("count", count, 0, 200), ("cell_height", cell, 64, 2160)):
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
            raise PipelineError(f"{stage}.qualitative.{key}={value!r}: allowed: an integer from {low} to {high}")
    frames = q.get("frames") or []
    if not isinstance(frames, (list, tuple)):
        frames = [frames]
    return {
        "count": count,
        "frames": list(frames),
        "cell_height": cell,
        "recording": parse_bool(f"{stage}.recording", settings.get("recording", False)),
    }


def viewer_problem(stage: str) -> str | None:
    """Why `{stage}.recording=true` cannot run here (no rerun-sdk), or None; found without importing it."""
    import importlib.util

    from vidihand.evaluation.recording import VIEWER_HINT

    if importlib.util.find_spec("rerun") is None:
        return f"{stage}.recording=true writes a Rerun .rrd file, but the rerun-sdk is not installed: {VIEWER_HINT}"
    return None


def node_cache_settings(cfg) -> dict | None:
    """`data.cache_dir` / `data.cache_limit_gb` / `data.cache_prefetch` as the loader takes them
    (vidihand.data.loader.build_loader's node_cache), None when no cache_dir is set (the default)."""
    data = cfg.get("data") or {}
    folder = data.get("cache_dir")
    if not folder:
        return None
    if "://" in str(folder):
        raise PipelineError(f"data.cache_dir={folder}: must be a folder on the node's local disk, not a URL")
    limit_gb, depth = data.get("cache_limit_gb", 100), data.get("cache_prefetch", 2)
    if not isinstance(limit_gb, (int, float)) or isinstance(limit_gb, bool) or limit_gb <= 0:
        raise PipelineError(f"data.cache_limit_gb={limit_gb!r}: must be a positive number of GB")
    if not isinstance(depth, int) or isinstance(depth, bool) or depth < 1:
        raise PipelineError(f"data.cache_prefetch={depth!r}: must be a whole number >= 1 (shards fetched at once)")
    return {"cache_dir": str(folder), "limit_bytes": int(limit_gb * 1e9), "depth": depth}


def stage_group(cfg: dict, group: str, keys: tuple[str, ...]) -> dict:
    """The config group `group` (conf/stages/GROUP.yaml, merged under GROUP), holding every key in `keys`.

    The defaults live in conf/ only: a config the CLI or `pipeline.config.load_config` composed
    has every key, so a missing one is a hand-made or outdated config, and it is named rather
    than filled in with a second copy of the default (which would drift from conf/).
    """
    values = cfg.get(group)
    values = values if isinstance(values, dict) else {}
    missing = [f"{group}.{key}" for key in keys if key not in values]
    if missing:
        raise PipelineError(
            f"the config has no {', '.join(missing)}: conf/stages/{group}.yaml sets "
            f"{'them' if len(missing) > 1 else 'it'}; compose the config with python -m pipeline (or "
            f"pipeline.config.load_config), or give it: {missing[0]}=..."
        )
    return values


def group_values(cls, cfg: dict, group: str) -> dict:
    """{field: value} of the frozen dataclass `cls` from config group `group`, as given (`stage_group`)."""
    import dataclasses

    names = tuple(f.name for f in dataclasses.fields(cls))
    values = stage_group(cfg, group, names)
    return {name: values[name] for name in names}
