"""Stages, their registry and DAG, and the two stage contracts.

Every stage declares its upstream stages and reports a `StageStatus`. Two kinds do work:

- an *itemised* stage (`ItemizedStage`, here) plans work items, skips those with a trusted
  completion record, runs the rest on the Ray runtime, collects deterministic failures into
  the artifact and merges what completed: plan -> items -> verify -> finalize;
- a *trained* stage (`TrainedStage`, pipeline/trained.py) runs a library training loop on Ray
  Train and resumes from its last checkpoint.

Every method takes the run's `RunContext` (pipeline/context.py), which plans each stage once
per run.
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from cache_schema import artifact as art
from cache_schema import integrity
from cache_schema.layout import ArtifactSchema
from pipeline import faults
from pipeline.context import RunContext
from pipeline.errors import PipelineError  # noqa: F401 — part of this module's interface

log = logging.getLogger("pipeline")


@dataclass
class WorkItem:
    item_id: str
    payload: dict


@dataclass
class Plan:
    """What an itemised stage will do: its artifact, its provenance and its work items.

    `meta` is recorded in the artifact's `artifact.json` (plain JSON values only: grids, taps);
    `data` is what the driver computed while planning and needs again in `prepare`, `payloads`
    or `finalize` (tables, upstream paths): never written anywhere.
    """

    root: Path
    schema: ArtifactSchema
    provenance_inputs: dict
    items: list[WorkItem]
    meta: dict = field(default_factory=dict)
    data: dict = field(default_factory=dict)


@dataclass
class StageStatus:
    state: str  # complete | partial | missing | stale | damaged (status only: unreadable artifact.json)
    done: int = 0
    total: int = 0
    detail: str = ""

    def __str__(self) -> str:
        if self.state == "partial":
            text = f"partial {self.done} of {self.total}"
        elif self.state == "stale":
            text = "stale provenance"
        else:
            text = self.state
        return f"{text}{' — ' + self.detail if self.detail else ''}"


# --------------------------------------------------------------------------- registry

REGISTRY: dict[str, Stage] = {}


def register(stage: Stage) -> Stage:
    if stage.name in REGISTRY:
        raise ValueError(f"stage {stage.name!r} registered twice")
    REGISTRY[stage.name] = stage
    return stage


def dag_order(names: list[str] | None = None) -> list[Stage]:
    """Registered stages (or `names` and everything upstream of them) in dependency order."""
    wanted = [n for n, s in REGISTRY.items() if s.in_all] if names is None else names
    order: list[Stage] = []
    visiting: set[str] = set()

    def visit(name: str) -> None:
        if any(s.name == name for s in order):
            return
        if name in visiting:
            raise ValueError(f"stage graph has a cycle through {name!r}")
        visiting.add(name)
        for up in REGISTRY[name].upstream:
            if up in REGISTRY:  # an optional upstream this checkout lacks: upstream_for reports it
                visit(up)
        visiting.discard(name)
        order.append(REGISTRY[name])

    for name in wanted:
        visit(name)
    return order


def get_stage(name: str) -> Stage:
    if name not in REGISTRY:
        raise PipelineError(f"unknown stage {name!r}; known stages: all, {', '.join(REGISTRY)}")
    return REGISTRY[name]


# --------------------------------------------------------------------------- stages


class Stage:
    """What every stage has: a name, its upstream stages, its settings and a status."""

    name: str = ""
    upstream: tuple[str, ...] = ()
    description: str = ""
    in_all: bool = True  # part of `stage=all`
    # Runs with its artifacts on an object store (`paths.root=s3://…`, docs/object_storage.md). Every
    # stage of this checkout does; a new stage whose data files still need a POSIX folder keeps the
    # default and is refused up front there, by name (object_store_problems), until it says True.
    object_store: bool = False

    def settings(self, ctx: RunContext) -> dict:
        """The stage's own config group (`conf/stages/NAME.yaml`, merged under `NAME`)."""
        return dict(ctx.cfg.get(self.name) or {})

    def upstream_for(self, ctx: RunContext) -> tuple[str, ...]:
        """The upstream stages this config needs (some stages need none in some modes)."""
        return self.upstream

    def config_problems(self, ctx: RunContext, running: frozenset[str]) -> list[str]:
        """What in this config would make the stage refuse to run, one line each naming what to
        change (empty: nothing found).

        The job calls it for every stage it will run before the first one runs (`check_config`),
        so that a refusal the config alone decides (a fine-tune phase on a dataset the run does
        not decode, a tap beyond the sampling schedule) comes before hours of upstream work
        instead of after it. A check reads the config and at most an artifact's metadata: no
        data, no model weights, and it writes nothing. `running` names the stages of this job,
        for checks that depend on what an upstream stage of the same job will produce.
        """
        return []

    def input_problems(self, ctx: RunContext, running: frozenset[str]) -> list[str]:
        """What the config points at that is not there, one line each naming the key to change: a
        dataset root that does not exist or lacks its release's layout, a checkpoint file that is
        missing. Checked with `config_problems`, before any stage runs, by a few `stat`s and
        directory listings (no data read); separate because a config can be right while the
        machine it is checked on lacks the data (documented commands name placeholder paths)."""
        return []

    def status(self, ctx: RunContext) -> StageStatus:
        raise NotImplementedError

    def run(self, ctx: RunContext, runtime) -> int:
        """Do the stage's work; returns the exit code (0, or 1 when some work failed)."""
        raise NotImplementedError


class ItemizedStage(Stage):
    """plan -> items -> verify -> finalize, on Ray tasks or on a pool of model-holding actors."""

    work_fn: str = ""  # "module:function" run per item (tasks) or per item on an actor (actors)
    actor_setup: str = ""  # "module:function" building the per-actor context; empty = plain tasks

    # -- to implement ------------------------------------------------------------------
    def plan(self, ctx: RunContext) -> Plan:
        raise NotImplementedError

    def prepare(self, ctx: RunContext, plan: Plan) -> None:
        """Driver-side setup after the artifact is opened (e.g. create arrays)."""

    def fresh(self, plan: Plan, item: WorkItem, record: dict) -> bool:
        """A cheap check (no data read) that a completion record still answers this plan's item,
        e.g. that its input did not change; `status` counts only fresh records as done."""
        return True

    def verify(self, plan: Plan, item: WorkItem, record: dict) -> bool:
        """Whether an item with a completion record really holds what the record promises."""
        return True

    def finalize(self, ctx: RunContext, plan: Plan, complete: list[WorkItem]) -> None:
        """Merge per-item outputs once the run is over."""

    def actor_payload(self, ctx: RunContext, plan: Plan) -> dict:
        return {}

    def payloads(self, ctx: RunContext, plan: Plan, todo: list[WorkItem]) -> list[dict]:
        """Work payloads for the items to run; one per item unless a stage groups them (a
        payload covering several items lists them under `item_ids`)."""
        return [dict(it.payload, item_id=it.item_id) for it in todo]

    # -- shared ------------------------------------------------------------------------
    def planned(self, ctx: RunContext) -> Plan:
        """This run's plan of the stage, computed once (until an artifact changes)."""
        return ctx.once(("plan", self.name), lambda: self.plan(ctx))

    def status(self, ctx: RunContext) -> StageStatus:
        plan = self.planned(ctx)
        meta = art.read_meta(plan.root)
        if meta is None:
            return StageStatus("missing", 0, len(plan.items), str(plan.root))
        if meta.provenance != art.stable_hash(plan.provenance_inputs):
            return StageStatus(
                "stale",
                0,
                len(plan.items),
                f"{plan.root} has {meta.provenance[:12]}, config expects "
                f"{art.stable_hash(plan.provenance_inputs)[:12]}",
            )
        rows, trusted, stamped = self._cheap_check(plan)
        done = int(trusted.sum())
        finalized = art.read_finalized(plan.root) == art.stable_hash(sorted(it.item_id for it in plan.items))
        tables = integrity.table_problems(plan.root, full=False)
        if done == len(plan.items) and finalized and not tables:
            return StageStatus("complete", done, len(plan.items), str(plan.root))
        detail = str(plan.root) + (f"; {tables[0]}" if tables else "")
        if restamped := int(((rows >= 0) & ~trusted & stamped).sum()):
            detail += (
                f"; {restamped} item(s) have records but files with other stamps (a copied tree?): "
                f"python -m pipeline run stage={self.name} checks them by checksum and redoes only what differs"
            )
        return StageStatus("partial", done, len(plan.items), detail)

    def _cheap_check(self, plan: Plan, index=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per planned item: (its completion-index row or -1, trusted, stamped). Trusted: a record
        vouches for it, its input is unchanged (`fresh`) and its stamped data files still have
        their recorded size and mtime (one stat each; an item without stamps is trusted on its
        record). No data is read: this is what `status` and `stage=all` check."""
        index = index if index is not None else art.completion_index(plan.root)
        rows = index.positions([it.item_id for it in plan.items])
        have = rows >= 0
        stamped = np.zeros(len(rows), dtype=bool)
        if not have.any():
            return rows, have, stamped
        sel = np.flatnonzero(have)
        files = index.table.column("files").combine_chunks().take(pa.array(rows[sel]))
        stamped[sel] = np.asarray(files.value_lengths().fill_null(0)) > 0
        ok = np.where(stamped[sel], index.stamps_hold(rows[sel]), True)
        if type(self).fresh is not ItemizedStage.fresh:  # only stages that check inputs pay for records
            for j, i in enumerate(sel):
                if ok[j]:
                    ok[j] = self.fresh(plan, plan.items[i], index.record(int(rows[i])))
        have[sel] = ok
        return rows, have, stamped

    def run(self, ctx: RunContext, runtime) -> int:
        """Run the missing items; returns 0, or 1 when some items failed."""
        plan = self.planned(ctx)
        lock = art.ArtifactLock(plan.root, stale_after_s=ctx.lock_stale_after_s).acquire()
        try:
            art.open_or_create(
                plan.root, plan.schema.name, plan.schema.version, plan.provenance_inputs, plan.meta, force=ctx.force
            )
            self.prepare(ctx, plan)
            todo = self._todo(plan)
            skipped = len(plan.items) - len(todo)
            log.info(
                "%s: %d item(s) planned, %d complete, %d to run -> %s",
                self.name,
                len(plan.items),
                skipped,
                len(todo),
                plan.root,
            )
            started = time.time()
            manifests = self._execute(ctx, plan, todo, runtime) if todo else []
            failures = [{"item": m["item"], "error": m["error"]} for m in manifests if not m.get("ok")]
            for m in manifests:
                if m.get("ok") and m.get("warning"):
                    log.warning("%s: %s: %s", self.name, m["item"], m["warning"])
            art.write_failures(plan.root, failures)
            art.write_run_record(
                plan.root,
                {
                    "stage": self.name,
                    "started": started,
                    "seconds": time.time() - started,
                    "planned": len(plan.items),
                    "skipped": skipped,
                    "ran": len(todo),
                    "failed": len(failures),
                    "nodes": runtime.nodes() if todo else [],  # every node the run saw, and which it lost
                    "manifests": manifests,
                },
            )
            art.forget_index(plan.root)
            rows = art.completion_index(plan.root).positions([it.item_id for it in plan.items])
            complete = [it for it, r in zip(plan.items, rows) if r >= 0]
            everything = art.stable_hash(sorted(it.item_id for it in plan.items))
            # Nothing ran, the merged outputs already reflect every item and their tables hold
            # (SHA-256: a rerun is how a user repairs what validate found): merging again would
            # only rewrite the same tables.
            up_to_date = (
                not todo
                and len(complete) == len(plan.items)
                and art.read_finalized(plan.root) == everything
                and not integrity.table_problems(plan.root, full=True)
            )
            if not up_to_date:
                lock.ensure_held()  # a run whose lock or lease was taken over writes no merged outputs
                self.finalize(ctx, plan, complete)
                integrity.record_tables(plan.root, f"python -m pipeline run stage={self.name}")
                if len(complete) == len(plan.items):
                    art.write_finalized(plan.root, sorted(it.item_id for it in plan.items))
        finally:
            lock.release()
            ctx.forget()  # this artifact changed: downstream plans must read it again
        if failures:
            print(
                f"\n{self.name}: {len(failures)} of {len(plan.items)} item(s) failed "
                f"(report: {plan.root / art.FAILURES_FILE}):",
                file=sys.stderr,
            )
            for f in failures:
                print(f"  - {f['item']}: {f['error']}", file=sys.stderr)
            return 1
        print(
            f"{self.name}: {len(plan.items)} item(s) complete ({skipped} already done, {len(todo)} run) -> {plan.root}"
        )
        return 0

    def _todo(self, plan: Plan) -> list[WorkItem]:
        """The items without a trusted completion record. An item whose stamped files and input
        are unchanged (`_cheap_check`) is skipped unread; any other item with a record is
        verified in full (`verify`), and its record is dropped when that fails, so the item is
        redone (its damaged shard rewritten whole)."""
        index = art.completion_index(plan.root)
        rows, trusted, stamped = self._cheap_check(plan, index)
        todo, dropped, settled = [], [], []
        for i in np.flatnonzero(~(trusted & stamped)).tolist():  # only what the cheap check cannot clear
            item, row = plan.items[i], int(rows[i])
            if row < 0:
                todo.append(item)
                continue
            record = index.record(row)
            if self.fresh(plan, item, record) and self.verify(plan, item, record):
                if stamped[i] and not trusted[i]:  # same bytes under new stamps: a copied tree
                    settled.append(record)
                continue
            log.warning("%s: item %s failed verification; redoing it", self.name, item.item_id)
            dropped.append(item.item_id)
            todo.append(item)
        if settled:
            # Settled by the recorded checksums once, then re-stamped: the next status trusts them unread.
            log.info(
                "%s: %d item(s) whose files have new stamps (a copied tree?) hold their recorded checksums; "
                "re-stamped, not redone",
                self.name,
                len(settled),
            )
            art.restamp_done(plan.root, settled)
        if dropped:
            art.remove_done_many(plan.root, dropped)
        return todo

    def _execute(self, ctx: RunContext, plan: Plan, todo: list[WorkItem], runtime) -> list[dict]:
        settings = self.settings(ctx)
        injected = dict(ctx.cfg.get("faults") or {})  # test-only fault injection (pipeline/faults.py)
        payloads = [dict(p, faults=injected) if injected else p for p in self.payloads(ctx, plan, todo)]
        num_cpus = float(settings.get("num_cpus", 1))
        num_gpus = float(settings.get("num_gpus", 0))
        if self.actor_setup:
            return runtime.map_actors(
                self.name,
                self.actor_setup,
                self.actor_payload(ctx, plan),
                self.work_fn,
                payloads,
                int(settings.get("num_actors", 1)),
                num_cpus,
                num_gpus,
            )
        return runtime.map_tasks(self.name, self.work_fn, payloads, num_cpus, num_gpus)


def check_config(stages: list[Stage], ctx: RunContext, inputs: bool = True) -> None:
    """Refuse (PipelineError, exit 2) a job any of whose stages' `config_problems` (and, with
    `inputs`, `input_problems`) finds something, naming every problem of every stage at once,
    before any of them has run."""
    running = frozenset(s.name for s in stages)
    found = [f"{s.name}: {problem}" for s in stages for problem in object_store_problems(s, ctx)]
    if found:  # before any other check: those would read the store with a stage that cannot
        raise PipelineError(
            "this config cannot run (nothing was run; change what is named and rerun):\n  " + "\n  ".join(found)
        )
    found = [f"{s.name}: {problem}" for s in stages for problem in s.config_problems(ctx, running)]
    if inputs:
        found += [f"{s.name}: {problem}" for s in stages for problem in s.input_problems(ctx, running)]
    if found:
        raise PipelineError(
            "this config cannot run (nothing was run; change what is named and rerun):\n  " + "\n  ".join(found)
        )
    runtime = getattr(ctx, "runtime", None)  # the job's Ray runtime (pipeline/cli.py run_job sets it)
    if inputs and runtime is not None:  # what the stages ask of the cluster, files every node must see
        from pipeline.preflight import check_cluster

        check_cluster(stages, ctx, runtime)


def object_store_problems(stage: Stage, ctx: RunContext) -> list[str]:
    """A stage that does not run on an object store yet, asked to: `paths.root` or one of the
    stage's own path options (`infer.output=s3://…`) is a URL."""
    if stage.object_store:
        return []
    from cache_schema.storage import is_object_url

    named = [("paths.root", (ctx.cfg.get("paths") or {}).get("root"))]
    own = ctx.cfg.get(stage.name) or {}
    named += [(f"{stage.name}.{k}", v) for k, v in own.items() if isinstance(v, str)]
    named += [(f"{stage.name}.{k}", x) for k, v in own.items() if isinstance(v, list) for x in v if isinstance(x, str)]

    def is_url(value: str) -> bool:
        try:
            return is_object_url(value)
        except Exception:  # another scheme (http://): not a storage location, other checks name it
            return False

    urls = [f"{key}={value}" for key, value in named if value and "://" in value and is_url(value)]
    if not urls:
        return []
    return [
        f"does not run on an object store yet ({', '.join(urls)}); docs/object_storage.md lists the stages that do. "
        f"Run {stage.name} with a local or mounted paths.root (a copy of the run tree: aws s3 sync works either way)"
    ]


def check_upstream(stage: Stage, ctx: RunContext) -> None:
    """Refuse to run a stage whose inputs are not complete, naming the command that builds them."""
    for name in stage.upstream_for(ctx):
        if name not in REGISTRY:
            raise PipelineError(f"stage {stage.name!r} needs stage {name!r}, which this checkout does not have")
        status = REGISTRY[name].status(ctx)
        if status.state == "complete":
            continue
        if status.state == "partial" and ctx.cfg.get("allow_partial_upstream", False):
            log.warning("%s: upstream %s is %s; continuing (allow_partial_upstream=true)", stage.name, name, status)
            continue
        raise PipelineError(
            f"stage {stage.name!r} needs the output of stage {name!r}, which is {status}. "
            f"Build it first: python -m pipeline run stage={name} (same overrides), or run stage=all"
            + (" — or pass allow_partial_upstream=true to use the complete part" if status.state == "partial" else "")
        )


def record_done(
    payload: dict, root: str | Path, item_id: str, checksum: str, info: dict | None = None, files: list | None = None
) -> None:
    """Worker side: an item's completion record, written after all of its data.

    `files` are `cache_schema.records.stamp`s of the data files the item wrote (checked cheaply
    on resume and by `status`). A test may ask (config `faults.crash_after_data`, carried in the
    payload) for the worker to die right here, between data and record, as `kill -9` would.
    """
    faults.crash_before_record(payload.get("faults"), item_id)
    art.write_done(root, item_id, checksum, info, files)


def record_done_many(payload: dict, root: str | Path, entries: list[dict]) -> None:
    """Worker side: ONE completion record for every item a payload finished (`records.entry`
    dicts), after all of their data. The fault switch applies to each item as in `record_done`;
    a kill here loses the records of the whole payload, i.e. of the items in flight."""
    for e in entries:
        faults.crash_before_record(payload.get("faults"), e["item"])
    if entries:
        art.write_done_many(root, entries)
