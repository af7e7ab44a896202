"""Command line: `run` executes stages, `status` reports their artifacts. Both take Hydra
overrides, `--cfg job`, and (for `run`) `-m` multirun sweeps.

Hydra is only the front end: each job turns its config into a plain dict before any stage
sees it, and stages hand workers plain dicts, never Hydra objects (docs/architecture.md).
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from pipeline.config import CONF_DIR, plain_config

USAGE = """usage: python -m pipeline {run,status,report} [stage=NAME] [group=option] [key=value ...]

  run      run one stage (stage=NAME) or every stage in DAG order (stage=all, the default),
           skipping complete work; -m for a multirun sweep (its jobs run concurrently on the
           Ray cluster, docs/sweeps.md); --cfg job prints the config
  status   print each stage's artifact state for the current config, and the last sweep's jobs
  report   the paper's ablation tables from the evaluations of one or more run trees
           (report.roots=[...], default paths.root; docs/sweeps.md)
"""

log = logging.getLogger("pipeline")


def _setup_logging(cfg: dict) -> None:
    level = getattr(logging, str(cfg.get("log_level", "INFO")).upper(), logging.INFO)
    logging.getLogger("pipeline").setLevel(level)
    logging.getLogger("vidihand").setLevel(level)
    logging.getLogger("cache_schema").setLevel(level)


def _use_storage_settings(cfg: dict) -> dict[str, str]:
    """The `storage` keys in this process (the driver stages and uploads too): the client options
    for every store it opens (`configure`, which also hands them to its workers), and
    `storage.scratch_dir` / `storage.stage_limit_gb` as the variables the storage layer reads, also
    returned for the Ray workers' env. After validate, which has checked them."""
    import os

    from cache_schema.storage import configure
    from pipeline.settings import storage_env

    configure((cfg.get("storage") or {}).get("client"))
    env = storage_env(cfg)
    os.environ.update(env)
    return env


def _redact_logged_credentials(cfg: dict) -> None:
    """Hydra wrote this run's overrides and config into its log folder before the job started; a
    credential given there (`+storage.client.config.secret_access_key=…`, which validate refuses)
    is replaced by `<redacted>` in those files, so the refusal leaves no secret on disk."""
    from pipeline.settings import secret_storage_values

    secrets = secret_storage_values(cfg)
    if not secrets:
        return
    try:
        from hydra.core.hydra_config import HydraConfig

        folder = Path(HydraConfig.get().runtime.output_dir) / ".hydra"
    except (ImportError, ValueError):
        return
    for path in folder.glob("*.yaml"):
        text = path.read_text()
        for secret in secrets:
            text = text.replace(secret, "<redacted>")
        path.write_text(text)


def run_job(cfg: dict) -> int:
    """Run the configured stage(s) (pipeline/dag.py). Returns the process exit code."""
    from cache_schema.artifact import ArtifactError
    from cache_schema.storage import StorageError
    from cache_schema.tables import TableError
    from pipeline import dag
    from pipeline.context import RunContext
    from pipeline.runtime import Runtime
    from pipeline.settings import validate
    from pipeline.stage import PipelineError

    _setup_logging(cfg)
    ctx = RunContext(cfg)
    runtime = Runtime(cfg.get("ray") or {})
    ctx.runtime = runtime  # check_config's cluster checks join it (pipeline/preflight.py)
    _redact_logged_credentials(cfg)
    try:
        validate(cfg)  # a malformed value is refused (exit 2) before any work
        runtime.worker_env.update(_use_storage_settings(cfg))
        check_storage(cfg)
        return dag.run(ctx, runtime)
    except (PipelineError, ArtifactError, TableError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except StorageError as exc:  # the store failed the driver mid-stage: what is recorded complete stays
        print(f"error: {exc}\n(complete work is kept; rerun the same command to resume)", file=sys.stderr)
        return 1
    finally:
        runtime.shutdown()


def storage_urls(cfg: dict, prefix: str = "") -> list[tuple[str, str]]:
    """(key, value) of every config value that names an object-store location."""
    from cache_schema.storage import is_object_url

    found = []
    items = cfg.items() if isinstance(cfg, dict) else enumerate(cfg) if isinstance(cfg, list) else ()
    for k, v in items:
        key = f"{prefix}.{k}" if prefix and isinstance(k, str) else f"{prefix}[{k}]" if prefix else str(k)
        if isinstance(v, (dict, list)):
            found += storage_urls(v, key)
        elif isinstance(v, str) and "://" in v:
            try:
                if is_object_url(v):
                    found.append((key, v))
            except Exception:  # another scheme (http://): not a storage location; other checks name it
                continue
    return found


def check_storage(cfg: dict) -> None:
    """One listing request per bucket the config names (`paths.root`, and any input or output
    option that is a URL): a missing bucket, denied access or an endpoint that does not answer
    (after the layer's bounded retries) is refused here, by name, before any stage plans work,
    instead of failing every item hours in. Raises PipelineError (exit 2); writes nothing."""
    from cache_schema.storage import ObjectPath, StorageError, storage_for
    from pipeline.stage import PipelineError

    seen, found = set(), []
    named = storage_urls({k: v for k, v in cfg.items() if k != "hydra"})
    for key, url in sorted(named, key=lambda kv: kv[0] != "paths.root"):  # the root first: it names the bucket
        try:
            where = ObjectPath(url)
        except StorageError:
            continue  # a malformed URL: validate names it
        if (where.scheme, where.bucket) in seen:
            continue
        seen.add((where.scheme, where.bucket))
        try:
            storage_for(url).check()
        except StorageError as exc:
            found.append(f"{key}={url}: {exc}")
    if found:
        raise PipelineError("the storage this config names cannot be used (nothing was run):\n  " + "\n  ".join(found))


def status_job(cfg: dict) -> int:
    """Print every stage's state (pipeline/dag.py), then the last sweep's jobs. Exit 2 only when a
    stage whose upstream is complete cannot report (a config error, a damaged artifact)."""
    from pipeline import dag
    from pipeline.context import RunContext
    from pipeline.settings import validate
    from pipeline.stage import PipelineError
    from pipeline.sweep import status_lines

    _setup_logging(cfg)
    _redact_logged_credentials(cfg)
    try:
        validate(cfg)
        _use_storage_settings(cfg)
        check_storage(cfg)
        dag.require_stages()
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    ctx = RunContext(cfg)
    errors = dag.print_status(ctx)
    try:
        for line in status_lines(ctx.layout.root):
            print(line)
    except PipelineError as exc:
        errors.append(str(exc))
    for error in errors:
        print(f"error: {error}", file=sys.stderr)
    return 2 if errors else 0


def report_job(cfg: dict) -> int:
    """Write the paper's ablation tables from the finished evaluations of `report.roots`."""
    from pipeline.report import write_ablation_report
    from pipeline.stage import PipelineError

    _setup_logging(cfg)
    try:
        return write_ablation_report(cfg)
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


_EXIT = {"code": 0}


def _hydra_entry(job):
    @hydra.main(version_base=None, config_path=CONF_DIR, config_name="config")
    def entry(cfg: DictConfig) -> None:
        from pipeline.errors import PipelineError

        try:
            plain = plain_config(cfg)
        except PipelineError as exc:  # nothing ran: exit 2, as for any other config error
            print(f"error: {exc}", file=sys.stderr)
            _EXIT["code"] = max(_EXIT["code"], 2)
            return
        code = job(plain)
        _EXIT["code"] = max(_EXIT["code"], code)

    return entry


# Hydra flags that take a value; `--info` takes one optionally (one of INFO_CHOICES).
VALUE_FLAGS = {
    "--cfg",
    "-c",
    "--package",
    "-p",
    "--config-name",
    "-cn",
    "--config-dir",
    "-cd",
    "--config-path",
    "-cp",
    "--experimental-rerun",
}
INFO_CHOICES = {"all", "config", "defaults", "defaults-tree", "plugins", "searchpath"}


def flags_first(args: list[str]) -> list[str]:
    """Hydra's argparse rejects overrides after a flag (`a=1 -m b=2`); put flags first so any order works."""
    flags, overrides, i = [], [], 0
    while i < len(args):
        token = args[i]
        if token.startswith("-"):  # overrides start with a key, `+` or `~`, never `-`
            flags.append(token)
            takes = token in VALUE_FLAGS or (token == "--info" and i + 1 < len(args) and args[i + 1] in INFO_CHOICES)
            if takes and i + 1 < len(args):
                flags.append(args[i + 1])
                i += 1
        else:
            overrides.append(token)
        i += 1
    return flags + overrides


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(USAGE)
        return 0 if argv else 2
    command, rest = argv[0], argv[1:]
    jobs = {"run": run_job, "status": status_job, "report": report_job}
    if command not in jobs:
        print(f"unknown command {command!r}\n\n{USAGE}", file=sys.stderr)
        return 2
    from pipeline import sweep

    sys.argv = [f"python -m pipeline {command}"] + flags_first(rest)
    _EXIT["code"] = 0
    # A `run -m` goes to our launcher (hydra_plugins/vidihand_launcher: concurrent jobs); any other
    # command's multirun runs its jobs one by one in this process, as Hydra's basic launcher does.
    sweep.COMMAND["name"] = command
    sweep.RESULT["code"] = 0
    from pipeline.paths import register_resolvers

    register_resolvers()  # ${log_root:...} in hydra.run.dir
    try:
        _hydra_entry(jobs[command])()
    except KeyboardInterrupt:  # Ctrl-C: not "some items failed" (exit 1), and never silent
        print("\ninterrupted; rerun the same command to resume (complete work is kept)", file=sys.stderr)
        return 130
    return max(_EXIT["code"], sweep.RESULT["code"])
