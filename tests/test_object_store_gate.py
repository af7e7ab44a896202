"""Which stages take an object-store root. Every stage of this checkout runs there, fine-tuning on
(encode and finetune included); a stage that has not said it does (`Stage.object_store` False, the
default) is refused up front, naming the stage and the URL, before anything reads the store. Only
the config is looked at: no request is sent (the bucket here does not exist)."""

from __future__ import annotations

import pytest

import stages  # noqa: F401 — registers the stages
from pipeline.config import load_config
from pipeline.context import RunContext
from pipeline.stage import REGISTRY, PipelineError, Stage, check_config, object_store_problems

ROOT = "paths.root=s3://lab/vidihand/demo"


def refused(*overrides: str) -> dict[str, list[str]]:
    ctx = RunContext(load_config(["experiment=demo", *overrides]))
    return {name: p for name, stage in REGISTRY.items() if (p := object_store_problems(stage, ctx))}


def test_every_stage_takes_a_bucket_fine_tuning_on_or_off():
    assert refused(ROOT) == {}  # the demo fine-tunes: encode and finetune run there
    assert refused(ROOT, "finetune.enabled=false") == {}
    assert refused() == {}


class _PosixOnly(Stage):
    """A stage that has not said it runs on an object store (the default)."""

    name = "posix_only"


def test_a_stage_not_marked_for_object_stores_is_refused_by_name_before_anything_runs():
    ctx = RunContext(load_config(["experiment=demo", ROOT, "+posix_only.output=s3://lab/out"]))
    found = object_store_problems(_PosixOnly(), ctx)
    assert len(found) == 1
    assert found[0].startswith(f"does not run on an object store yet ({ROOT}, posix_only.output=s3://lab/out)")
    with pytest.raises(PipelineError, match="posix_only: does not run on an object store yet"):
        check_config([_PosixOnly(), REGISTRY["decode"]], ctx)
    local = RunContext(load_config(["experiment=demo"]))
    assert object_store_problems(_PosixOnly(), local) == []  # a local root: nothing to refuse


def test_infer_s_own_options_may_name_a_bucket_with_a_local_root():
    overrides = ["experiment=demo", "infer.output=s3://lab/out", "infer.inputs=[s3://lab/clips]"]
    ctx = RunContext(load_config(overrides))
    assert object_store_problems(REGISTRY["infer"], ctx) == []
