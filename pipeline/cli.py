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
from omegaconf import DictConfig, OmegaConf

CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")
USAGE = """usage: python -m pipeline {run,status,report} [stage=NAME] [group=option] [key=value ...]

  run      run one stage (stage=NAME) or every stage in DAG order (stage=all, the default),
           skipping complete work; -m for a multirun sweep (its jobs run concurrently on the
           Ray cluster, docs/sweeps.md); --cfg job prints the config
  status   print each stage's artifact state for the current config, and the last sweep's jobs
  report   the paper's ablation tables from the evaluations of one or more run trees
           (report.roots=[...], default paths.root; docs/sweeps.md)
"""

log = logging.getLogger("pipeline")


def _plain(cfg: DictConfig) -> dict:
    """The job's config as plain values, every path option absolute (pipeline/paths.py: workers on
    other nodes must not resolve a relative path against their own working directory).

    A mandatory value nobody set (`???`) that another value refers to (e.g. `hand_model.path`, which
    each MANO dataset passes its source) cannot be resolved: that is a PipelineError naming every
    unset key, not OmegaConf's traceback."""
    from omegaconf.errors import InterpolationToMissingValueError, MissingMandatoryValue

    from pipeline.errors import PipelineError
    from pipeline.paths import absolute_paths

    try:
        plain = OmegaConf.to_container(cfg, resolve=True)
    except (MissingMandatoryValue, InterpolationToMissingValueError):
        unset = [k for k in _unset_keys(OmegaConf.to_container(cfg, resolve=False)) if not k.startswith("hydra.")]
        raise PipelineError(
            "invalid config:\n  "
            + "\n  ".join(f"{key} is not set (???); give it on the command line, e.g. {key}=..." for key in unset)
        ) from None
    return absolute_paths(plain)


def _unset_keys(node, prefix: str = "") -> list[str]:
    """Every dotted key of an unresolved plain config that still holds Hydra's `???`."""
    if node == "???":
        return [prefix]
    if isinstance(node, dict):
        return [k for name, v in node.items() for k in _unset_keys(v, f"{prefix}.{name}" if prefix else str(name))]
    return []


def _setup_logging(cfg: dict) -> None:
    level = getattr(logging, str(cfg.get("log_level", "INFO")).upper(), logging.INFO)
    logging.getLogger("pipeline").setLevel(level)
    logging.getLogger("vidihand").setLevel(level)
    logging.getLogger("cache_schema").setLevel(level)


def run_job(cfg: dict) -> int:
    """Run the configured stage(s). Returns the process exit code."""
    import stages  # noqa: F401 — registers the stages
    from cache_schema.artifact import ArtifactError
    from cache_schema.tables import TableError
    from pipeline.context import RunContext
    from pipeline.runtime import Runtime
    from pipeline.settings import validate
    from pipeline.stage import REGISTRY, PipelineError, check_config, check_upstream, dag_order, get_stage

    _setup_logging(cfg)
    name = str(cfg.get("stage", "all"))
    ctx = RunContext(cfg)
    runtime = Runtime(cfg.get("ray") or {})
    try:
        validate(cfg)  # a malformed value is refused (exit 2) before any work
        if name == "all":
            # Every stage this job may run checks its config before the first one runs: a refusal
            # the config alone decides must not wait for hours of upstream work.
            stop_after = cfg.get("stop_after")
            order = dag_order([str(stop_after)] if stop_after else None)
            if stop_after and not get_stage(str(stop_after)).in_all:
                raise PipelineError(f"stop_after={stop_after} is not a stage of stage=all")
            check_config([s for s in order if all(u in REGISTRY for u in s.upstream_for(ctx))], ctx)
            for stage in order:
                absent = [u for u in stage.upstream_for(ctx) if u not in REGISTRY]
                if absent:
                    print(f"{stage.name}: skipped (needs stage(s) {absent}, not in this checkout)")
                    continue
                if not ctx.force and stage.status(ctx).state == "complete":  # force: even a damaged one reruns
                    print(f"{stage.name}: complete, skipped")
                    continue
                code = stage.run(ctx, runtime)
                if code != 0:
                    print(
                        f"stage=all stopped after {stage.name!r} failed; fix the inputs above and rerun "
                        "(complete work is kept)",
                        file=sys.stderr,
                    )
                    return code
            return 0
        stage = get_stage(name)
        check_config([stage], ctx)
        check_upstream(stage, ctx)
        return stage.run(ctx, runtime)
    except (PipelineError, ArtifactError, TableError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        runtime.shutdown()


def status_job(cfg: dict) -> int:
    """Print every stage's state. Never requires upstream outputs: a stage that cannot be planned
    because an upstream stage is not complete is reported as missing, waiting for it. Exit 2 only
    when a stage whose upstream is complete cannot report (a config error, a damaged artifact)."""
    import stages  # noqa: F401 — registers the stages
    from cache_schema.artifact import ArtifactError, DamagedMeta
    from cache_schema.tables import TableError
    from pipeline.context import RunContext
    from pipeline.settings import validate
    from pipeline.stage import REGISTRY, PipelineError, StageStatus, dag_order

    _setup_logging(cfg)
    try:
        validate(cfg)
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    ctx = RunContext(cfg)
    width = max(len(s.name) for s in dag_order())
    states: dict[str, str] = {}
    errors = []
    from pipeline.stage import object_store_problems

    for stage in dag_order():
        if object_store_problems(stage, ctx):  # a stage that cannot read a run tree on a store yet
            states[stage.name] = "unavailable"
            print(f"{stage.name:<{width}}  not on an object store yet (docs/object_storage.md)")
            continue
        try:
            status = stage.status(ctx)
        except DamagedMeta as exc:  # reported, and repaired by a run with force=true
            status = StageStatus("damaged", detail=str(exc))
        except (PipelineError, ArtifactError, TableError) as exc:
            waiting = [
                f"{u} ({states.get(u, 'not in this checkout' if u not in REGISTRY else 'unknown')})"
                for u in stage.upstream_for(ctx)
                if states.get(u) != "complete"
            ]
            if not waiting:
                errors.append(f"{stage.name}: {exc}")
                states[stage.name] = "error"
                print(f"{stage.name:<{width}}  error — {exc}")
                continue
            status = StageStatus("missing", detail=f"waits for {', '.join(waiting)}")
        states[stage.name] = status.state
        print(f"{stage.name:<{width}}  {status}")
    try:
        from pipeline.sweep import status_lines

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
            plain = _plain(cfg)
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
