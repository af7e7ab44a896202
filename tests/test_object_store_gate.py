"""Which stages take an object-store root: the ones that do run there; encode and finetune (when
fine-tuning is on) are refused up front, naming the stage and the URL, before anything reads the
store. Only the config is looked at: no request is sent (the bucket here does not exist)."""

from __future__ import annotations

import stages  # noqa: F401 — registers the stages
from pipeline.config import load_config
from pipeline.context import RunContext
from pipeline.stage import REGISTRY, object_store_problems

ROOT = "paths.root=s3://lab/vidihand/demo"


def refused(*overrides: str) -> dict[str, list[str]]:
    ctx = RunContext(load_config(["experiment=demo", *overrides]))
    return {name: p for name, stage in REGISTRY.items() if (p := object_store_problems(stage, ctx))}


def test_fine_tuning_on_a_bucket_is_refused_by_name_and_the_other_stages_are_not():
    found = refused(ROOT)
    assert sorted(found) == ["encode", "finetune"]
    assert found["finetune"][0].startswith(f"does not run on an object store yet ({ROOT})")
    assert refused(ROOT, "finetune.enabled=false") == {}
    assert refused() == {}  # a local root: nothing to refuse


def test_infer_s_own_options_may_name_a_bucket_with_a_local_root():
    overrides = ["experiment=demo", "infer.output=s3://lab/out", "infer.inputs=[s3://lab/clips]"]
    ctx = RunContext(load_config(overrides))
    assert object_store_problems(REGISTRY["infer"], ctx) == []
