"""One validation layer for the config values the pipeline reads as numbers, flags or inputs.

`validate(cfg)` runs before any stage plans: a value of the wrong type or out of range is a
`PipelineError` (exit 2) naming the key, the value given and what is allowed — never a
traceback, and never a silent conversion (`num_frames=17.5` is not 17, `true` is not 1).
"""

from __future__ import annotations

import math
from typing import Any

from pipeline.context import parse_bool
from pipeline.resources import worker_range
from pipeline.stage import PipelineError

MISSING = "???"  # Hydra's mark of a mandatory value nobody set
MAX_FAILURES = ("finetune.max_failures", "train_decoder.max_failures")  # Ray Train restarts (pipeline/restarts.py)


def _show(value: Any) -> str:
    if value is None or isinstance(value, bool):
        return {None: "null", True: "true", False: "false"}[value]
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _get(cfg: dict, dotted: str) -> tuple[bool, Any]:
    node: Any = cfg
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return False, None
        node = node[part]
    return True, node


def int_problem(key: str, value: Any, low: int, high: int | None = None) -> str | None:
    """What is wrong with `key=value` as an integer in [low, high] (no upper bound when `high` is
    None), in the words of a config refusal; None when nothing is."""
    allowed = f"an integer from {low}" + (f" to {high}" if high is not None else " up")
    if isinstance(value, bool) or not isinstance(value, int):
        return f"{key}={_show(value)} is not an integer; allowed: {allowed}"
    if value < low or (high is not None and value > high):
        return f"{key}={value} is out of range; allowed: {allowed}"
    return None


def workers_problem(key: str, value: Any) -> str | None:
    """A Ray Train stage's worker count: an integer from 1, or an elastic range `[min, max]` of two
    (Ray Train's `(min_workers, max_workers)`: the phase runs on as many as the cluster has room for)."""
    if not isinstance(value, (list, tuple)):
        return int_problem(key, value, 1)
    allowed = "an integer from 1 up, or an elastic range [min, max] of two such integers with min <= max"
    ints = all(isinstance(v, int) and not isinstance(v, bool) for v in value)
    if len(value) != 2 or not ints or min(value) < 1 or value[0] > value[1]:
        return f"{key}={_show(list(value))} is not allowed; allowed: {allowed}"
    return None


def _number(key: str, value: Any, low: float) -> str | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return f"{key}={_show(value)} is not a number; allowed: a number of seconds, at least {low:g}"
    if value < low:
        return f"{key}={value} is out of range; allowed: a number of seconds, at least {low:g}"
    return None


def dataset_parts(cfg: dict) -> list[tuple[str, str, dict]]:
    """(config key prefix, part name, dataset config) of every dataset this run decodes, by name.

    A composed dataset (`dataset.parts`, e.g. conf/dataset/mix.yaml) gives each of its parts,
    keyed `dataset.parts.NAME`; each keeps its own source, segment length and preprocessing (and
    so its own grid), and its segment ids start with its own dataset name, so they never collide.
    A plain one gives itself, keyed `dataset`, named by its `name`. The order by name is the order
    `decode` plans the parts in, and so decides their rows. Entries that are not mappings are left
    out (this runs before validation has said what is wrong with them)."""
    ds = cfg.get("dataset")
    if not isinstance(ds, dict):
        return []
    parts = ds.get("parts")
    if isinstance(parts, dict) and parts:
        return [(f"dataset.parts.{name}", name, parts[name]) for name in sorted(parts) if isinstance(parts[name], dict)]
    return [("dataset", ds.get("name", "dataset"), ds)]


def _unset(prefix: str, node: Any) -> list[str]:
    """Every key under `node` still holding Hydra's `???`."""
    if node == MISSING:
        return [prefix]
    if isinstance(node, dict):
        return [k for name, v in node.items() for k in _unset(f"{prefix}.{name}", v)]
    if isinstance(node, list):
        return [k for i, v in enumerate(node) for k in _unset(f"{prefix}[{i}]", v)]
    return []


def problems(cfg: dict) -> list[str]:
    """What is wrong with `cfg`, one line per key (empty when every checked value is allowed)."""
    found: list[str] = []
    for key in ("force", "allow_partial_upstream"):
        present, value = _get(cfg, key)
        if present:
            try:
                parse_bool(key, value)
            except PipelineError as exc:
                found.append(str(exc))
    present, value = _get(cfg, "lock_stale_after_s")
    if present:
        found.append(_number("lock_stale_after_s", value, 30))  # three 10 s heartbeats: see ArtifactLock
    present, value = _get(cfg, "paths.root")
    if present and isinstance(value, str) and "://" in value and not value.startswith("file://"):
        # an object store (cache_schema/storage/); a stage that cannot run there yet refuses by name
        # (pipeline/stage.py object_store_problems). Here only the URL itself is checked.
        from cache_schema.storage import ObjectPath, StorageError

        try:
            ObjectPath(value)
        except StorageError as exc:
            found.append(f"paths.root: {exc}")
    present, value = _get(cfg, "storage.client")
    if present and value is not None:
        found += storage_option_problems(value)
    present, value = _get(cfg, "data.cache_dir")
    if present and isinstance(value, str) and "://" in value:
        found.append(f"data.cache_dir={value}: must be a folder on each node's local disk, not a URL")
    found += _scratch_problems(cfg)
    for key in ("ray.max_retries", "ray.oom_retries", "ray.crash_retries", *MAX_FAILURES):
        present, value = _get(cfg, key)
        if present:
            found.append(int_problem(key, value, 0, 100))
    present, value = _get(cfg, "extract.dtype")
    if present and value not in ("float16", "bfloat16", "float32"):  # vidihand/backbone/cast.py: CACHE_DTYPES
        found.append(f"extract.dtype={_show(value)} is not allowed; allowed: float16, bfloat16, float32")
    present, value = _get(cfg, "decode.input_hash")
    if present and value not in ("sample", "full"):
        found.append(f"decode.input_hash={_show(value)} is not allowed; allowed: sample, full")
    for key in ("decode.max_segments_per_item", "extract.shard_segments"):
        present, value = _get(cfg, key)
        if present:
            found.append(int_problem(key, value, 1))
    for prefix, _, part in dataset_parts(cfg):
        for key in _unset(prefix, part):
            found.append(f"{key} is not set (???); give it on the command line, e.g. {key}=...")
        checks = (("segment.num_frames", 1, None), ("preprocess.height", 8, 4320), ("preprocess.pad_multiple", 1, 256))
        for sub, low, high in checks:
            present, value = _get(part, sub)
            if present:
                found.append(int_problem(f"{prefix}.{sub}", value, low, high))
        present, inputs = _get(part, "kwargs.inputs")
        if present and inputs != MISSING:
            if isinstance(inputs, str):
                inputs = [inputs]
            if not isinstance(inputs, list) or not inputs:
                found.append(f"{prefix}.kwargs.inputs={_show(inputs)}: allowed: a non-empty list of files or folders")
            elif not all(isinstance(p, str) and p.strip() for p in inputs):
                found.append(f"{prefix}.kwargs.inputs={_show(inputs)}: every entry must be a file or folder path")
    found += _batch_problems(cfg)
    found += _backbone_problems(cfg)
    return [p for p in found if p]


def _scratch_problems(cfg: dict) -> list[str]:
    """`storage.scratch_dir`: null or a folder (not a URL: scratch is a node's own disk);
    `storage.stage_limit_gb`: null or a positive number."""
    found = []
    present, value = _get(cfg, "storage.scratch_dir")
    if present and value is not None:
        if not isinstance(value, str) or not value.strip():
            found.append(f"storage.scratch_dir={_show(value)}: allowed: null or a folder on each node's local disk")
        elif "://" in value:
            found.append(f"storage.scratch_dir={value}: must be a folder on each node's local disk, not a URL")
    present, value = _get(cfg, "storage.stage_limit_gb")
    if present and value is not None:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
            found.append(f"storage.stage_limit_gb={_show(value)}: allowed: null or a positive number of GB")
    return found


def storage_env(cfg: dict) -> dict[str, str]:
    """The environment variables `storage.scratch_dir` and `storage.stage_limit_gb` become, for the
    driver and every Ray worker of the run (`Runtime` puts them in the job's runtime env): library
    code (`cache_schema.storage.scratch_root`, `stage_input`) has no config and reads these. Keys
    left null give nothing, so each node's own `VIDIHAND_SCRATCH` / `VIDIHAND_STAGE_LIMIT_GB`
    (else the defaults) hold there."""
    from cache_schema.storage import SCRATCH_ENV, STAGE_LIMIT_ENV

    storage = cfg.get("storage") or {}
    env = {}
    if storage.get("scratch_dir"):
        env[SCRATCH_ENV] = str(storage["scratch_dir"])
    if storage.get("stage_limit_gb") is not None:
        env[STAGE_LIMIT_ENV] = repr(float(storage["stage_limit_gb"]))
    return env


def _backbone_problems(cfg: dict) -> list[str]:
    """The backbone-comparison switches (vidihand/backbone/modes.py): a known mode, DINOv3 refused."""
    bb = cfg.get("backbone")
    if not isinstance(bb, dict):
        return []
    from vidihand.conventions import DINOV3_MISSING, EXTRACTION_MODES

    found = []
    if bb.get("source") == "dinov3":
        found.append(f"backbone.source=dinov3: {DINOV3_MISSING}")
    mode = bb.get("extraction")
    if mode is not None and mode not in EXTRACTION_MODES:
        found.append(f"backbone.extraction={_show(mode)} is not allowed; allowed: {', '.join(EXTRACTION_MODES)}")
    return found


def _batch_problems(cfg: dict) -> list[str]:
    """Global batches the workers x accumulation steps do not divide (vidihand/training/batching.py)."""
    from vidihand.training.batching import BatchPlanError, batch_plan, usable_world_sizes

    def check(key: str, train: Any, workers: Any, workers_key: str) -> str | None:
        if not isinstance(train, dict) or "batch_size" not in train:
            return None
        bad = workers_problem(workers_key, workers)
        if bad:
            return bad
        low, high = worker_range(workers)
        accum, micro = train.get("grad_accum"), train.get("micro_batch")
        for world in sorted({low, high}):
            try:
                batch_plan(train["batch_size"], world, accum, micro, key=key)
            except BatchPlanError as exc:
                if low == high:
                    return f"{exc} ({workers_key}={workers})"
                # An elastic range: both ends must keep the global batch; a size in between that
                # does not runs on the next smaller one that does (pipeline/elastic.py).
                sizes = usable_world_sizes(train["batch_size"], low, high, accum, micro)
                return (
                    f"{workers_key}={_show(workers)}: {exc}; the sizes of this range that keep the global batch "
                    f"are {sizes}: give a range whose ends are among them"
                    + (f", e.g. {workers_key}=[{sizes[0]},{sizes[-1]}]" if len(sizes) > 1 else "")
                )
        return None

    found = []
    present, train = _get(cfg, "decoder.train")
    if present:
        workers = (cfg.get("train_decoder") or {}).get("num_workers", 1)
        found.append(check("decoder.train.batch_size", train, workers, "train_decoder.num_workers"))
    ft = cfg.get("finetune")
    if isinstance(ft, dict) and ft.get("enabled", True) and isinstance(ft.get("phases"), dict):
        per_phase = ft.get("phase_workers") or {}
        for name, phase in ft["phases"].items():
            if per_phase.get(name) is not None:
                workers, workers_key = per_phase[name], f"finetune.phase_workers.{name}"
            else:
                workers, workers_key = ft.get("num_workers", 1), "finetune.num_workers"
            found.append(check(f"finetune.phases.{name}.batch_size", phase, workers, workers_key))
    return found


# Keys of a store's own settings that hold (or are) credentials. A config is written to Hydra's
# log folder and shown by --cfg, so these come from the environment or the cloud's own files instead.
SECRET_OPTION = ("secret", "token", "password", "access_key", "account_key", "sas", "credential", "service_account")


def _is_secret_option(key) -> bool:
    return any(s in str(key).lower() for s in SECRET_OPTION)


def secret_storage_values(cfg: dict) -> list[str]:
    """The values of `storage.client.config` keys that hold credentials (to redact them from logs)."""
    client = (cfg.get("storage") or {}).get("client")
    config = client.get("config") if isinstance(client, dict) else None
    if not isinstance(config, dict):
        return []
    return [str(v) for k, v in config.items() if _is_secret_option(k) and v not in (None, "")]


def storage_option_problems(value) -> list[str]:
    """`storage.client`: known options of the right types, and no credentials among `config`'s keys."""
    from cache_schema.storage import StorageError, StorageOptions

    if not isinstance(value, dict):
        return [f"storage.client={_show(value)}: give a mapping (config, allow_http, max_retries, ...)"]
    try:
        StorageOptions.from_mapping(value)
    except StorageError as exc:
        return [str(exc)]
    except (TypeError, ValueError) as exc:
        return [f"storage.client: {exc}"]
    found = []
    if (value.get("max_retries") or 0) < 0 or (value.get("retry_timeout_s") or 1) <= 0:
        found.append("storage.client: max_retries must be >= 0 and retry_timeout_s > 0")
    secret = sorted(k for k in dict(value.get("config") or {}) if _is_secret_option(k))
    if secret:
        found.append(
            f"storage.client.config: {secret} would put credentials in the config (and so in Hydra's log folder); "
            "give them in the environment (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY, GOOGLE_APPLICATION_CREDENTIALS, "
            "AZURE_STORAGE_ACCOUNT_KEY) or the cloud's config files instead"
        )
    return found


def validate(cfg: dict) -> None:
    """Raise PipelineError naming every config value that is not allowed."""
    found = problems(cfg)
    if found:
        raise PipelineError("invalid config:\n  " + "\n  ".join(found))
