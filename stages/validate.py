"""`validate`: check every completed item of every artifact, report what is corrupt or missing.

For each itemized stage whose artifact exists: its provenance against the current config,
then every item with a completion record against what is on disk (checksums recomputed from
the data — shapes and dtypes are part of what they cover; a missing shard is corrupt, never
zeros), every record file's own checksum, and the SHA-256 of every merged table recorded in
`artifact.json`. Nothing is modified (beyond the completion index, a cache); the report
names the command that repairs each problem (rerunning a stage redoes exactly the items that
fail verification).
"""

from __future__ import annotations

import sys

from cache_schema import artifact as art
from cache_schema import integrity, records
from pipeline.context import RunContext
from pipeline.stage import REGISTRY, ItemizedStage, PipelineError, Stage, StageStatus, register


class ValidateStage(Stage):
    object_store = True  # its data files go through cache_schema/storage/ (docs/object_storage.md)
    name = "validate"
    upstream = ()
    in_all = False  # a check, not a producer: `stage=all` does not run it
    description = "verify checksums, shapes, dtypes and provenance of every artifact"

    def status(self, ctx: RunContext) -> StageStatus:
        return StageStatus("complete", 0, 0, "validate writes nothing; run it to check the others")

    def run(self, ctx: RunContext, runtime) -> int:
        problems = 0
        for stage in REGISTRY.values():
            if not isinstance(stage, ItemizedStage):
                continue
            try:
                plan = stage.planned(ctx)
            except PipelineError as exc:  # e.g. infer without a bundle: nothing of it to check
                print(f"{stage.name}: not checked ({exc})")
                continue
            meta = art.read_meta(plan.root)
            repair = f"python -m pipeline run stage={stage.name}"
            if meta is None:
                print(f"{stage.name}: missing ({plan.root}) — build it: {repair}")
                continue
            if meta.provenance != art.stable_hash(plan.provenance_inputs):
                problems += 1
                print(
                    f"{stage.name}: STALE provenance {meta.provenance[:12]} (config expects "
                    f"{art.stable_hash(plan.provenance_inputs)[:12]}: "
                    f"{art.describe_difference(meta.provenance_inputs, plan.provenance_inputs)}) — rebuild: "
                    f"{repair} force=true"
                )
                continue
            index = art.completion_index(plan.root)
            rows = index.positions([it.item_id for it in plan.items])
            corrupt, missing = [], []
            for item, row in zip(plan.items, rows):
                if row < 0:
                    missing.append(item.item_id)
                    continue
                record = index.record(int(row))
                if not (stage.fresh(plan, item, record) and stage.verify(plan, item, record)):
                    corrupt.append(item.item_id)
            damaged = records.damaged_record_files(plan.root)
            tables = integrity.table_problems(plan.root, full=True)
            ok = len(plan.items) - len(corrupt) - len(missing)
            print(
                f"{stage.name}: {ok} of {len(plan.items)} item(s) verified, {len(corrupt)} corrupt, "
                f"{len(missing)} missing ({plan.root})"
            )
            for item_id in corrupt:
                print(f"  CORRUPT {item_id} — repair: {repair}")
            for item_id in missing[:20]:
                print(f"  missing {item_id} — build: {repair}")
            if len(missing) > 20:
                print(f"  … and {len(missing) - 20} more missing")
            for name in damaged:
                print(f"  DAMAGED completion record done/{name} (its items count as missing) — repair: {repair}")
            for problem in tables:
                print(f"  CORRUPT table {problem} — repair: {repair}")
            problems += len(corrupt) + len(missing) + len(tables)
        if problems:
            print(f"validate: {problems} problem(s) found", file=sys.stderr)
            return 1
        print("validate: every artifact verified")
        return 0


register(ValidateStage())
