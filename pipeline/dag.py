"""Running the DAG: `stage=all` in dependency order, one stage after its upstream checks, and every
stage's state for `status` and for a sweep deciding what is left to do.

The stages are whatever registered in `pipeline.stage.REGISTRY` (importing the `stages` package
registers them: `python -m pipeline` does, in pipeline/__main__.py). Nothing here imports a stage.
"""

from __future__ import annotations

import sys

from cache_schema.artifact import ArtifactError, DamagedMeta
from cache_schema.tables import TableError
from pipeline.context import RunContext
from pipeline.errors import PipelineError
from pipeline.stage import (
    REGISTRY,
    Stage,
    StageStatus,
    check_config,
    check_upstream,
    dag_order,
    get_stage,
    object_store_problems,
)


def require_stages() -> None:
    """Refuse to plan with an empty registry: the caller composed the pipeline without its stages."""
    if not REGISTRY:
        raise PipelineError(
            "no stage is registered: import the `stages` package before running the pipeline "
            "(python -m pipeline does, pipeline/__main__.py)"
        )


def run(ctx: RunContext, runtime) -> int:
    """Run the configured `stage` (`all`: every stage of the DAG); returns the exit code."""
    require_stages()
    name = str(ctx.cfg.get("stage", "all"))
    if name == "all":
        return run_all(ctx, runtime)
    stage = get_stage(name)
    check_config([stage], ctx)
    check_upstream(stage, ctx)
    return stage.run(ctx, runtime)


def run_all(ctx: RunContext, runtime) -> int:
    """`stage=all` (through `stop_after`): every stage in DAG order, complete ones skipped, stopping
    at the first that fails. Every stage this job may run checks its config before the first one
    runs: a refusal the config alone decides must not wait for hours of upstream work."""
    stop_after = ctx.cfg.get("stop_after")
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


def print_status(ctx: RunContext) -> list[str]:
    """Print every stage's state, one line each; returns the errors (`stage: message`).

    Never requires upstream outputs: a stage that cannot be planned because an upstream stage is
    not complete is reported as missing, waiting for it. An error is a stage whose upstream is
    complete and that still cannot report (a config error, a damaged artifact)."""
    require_stages()
    width = max(len(s.name) for s in dag_order())
    states: dict[str, str] = {}
    errors = []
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
    return errors


def stage_states(cfg: dict, names: list[str] | None = None) -> dict[str, str]:
    """{stage: state} of the stages `stage=all` would run (or of `names`), as `status` reports them;
    a stage that cannot be planned yet (its upstream missing) is "missing"."""
    require_stages()
    ctx = RunContext(cfg)
    states = {}
    chosen: list[Stage] = [s for s in dag_order(names) if s.name in names] if names else dag_order()
    for stage in chosen:
        if any(u not in REGISTRY for u in stage.upstream_for(ctx)):
            continue  # skipped by the job as well (a stage this checkout lacks)
        try:
            states[stage.name] = stage.status(ctx).state
        except Exception:  # noqa: BLE001 — not plannable yet (upstream missing): not complete
            states[stage.name] = "missing"
    return states
