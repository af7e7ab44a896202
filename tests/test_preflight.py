"""A refusal the config alone decides comes before any stage runs (pipeline/stage.py: check_config):
`stage=all` checks every stage it will run first, so that a fine-tune phase on a dataset the run
does not decode is refused in seconds, not after `decode` and `encode` have run for hours."""

from __future__ import annotations

import pytest

import stages  # noqa: F401 — registers the stages (run_job runs them in this process)
from pipeline.cli import run_job
from pipeline.config import load_config
from pipeline.context import RunContext
from pipeline.stage import PipelineError, check_config, dag_order

ARCTIC = ["dataset=arctic", "paths.datasets.arctic=/data/arctic", "hand_model=mano", "hand_model.path=/models/mano"]
REAL = ["backbone=wan2_1_vace_1_3b", "backbone.path=/models/Wan2.1-VACE-1.3B-diffusers"]
# Stage 1b alone on ARCTIC, from the pretrained VACE branch (the README's real-data run).
MESH_ONLY = [
    "finetune=paper",
    "finetune.order=[mesh]",
    "finetune.phases.mesh.init_from=null",
    "finetune.phases.mesh.datasets=[arctic]",
    "finetune.phases.mesh.dataset_weights=null",
]


def problems_of(overrides: list[str]) -> str:
    """The message check_config gives for `stage=all` with these overrides ('' when it passes)."""
    ctx = RunContext(load_config(overrides))
    try:
        check_config(dag_order(), ctx, inputs=False)
    except PipelineError as exc:
        return str(exc)
    return ""


def test_stage_all_refuses_a_finetune_on_datasets_the_run_lacks_before_decode(tmp_path, capsys):
    root = tmp_path / "run"
    code = run_job(load_config([f"paths.root={root}", "finetune=paper"]))
    err = capsys.readouterr().err
    assert code == 2, err
    assert "nothing was run" in err and "finetune.phases.joint.datasets names ['egodex']" in err
    assert "finetune.order=[mesh]" in err and "finetune.enabled=false" in err  # what to change
    assert not root.exists()  # no artifact folder, not even the synthetic hand model


def test_real_data_refusal_and_the_valid_arctic_run():
    message = problems_of([*ARCTIC, *REAL, "finetune=paper"])
    assert "finetune.phases.joint.datasets names ['egodex']" in message
    assert "finetune.phases.mesh.datasets names ['hot3d']" in message
    mesh_alone = problems_of([*ARCTIC, *REAL, "finetune=paper", "finetune.order=[mesh]"])
    assert "init_from='joint' must name an earlier phase" in mesh_alone
    weights = problems_of([*ARCTIC, *REAL, *MESH_ONLY[:4]])
    assert "finetune.phases.mesh.dataset_weights names ['hot3d']" in weights
    assert problems_of([*ARCTIC, *REAL, *MESH_ONLY]) == ""
    assert problems_of([*ARCTIC, *REAL, "finetune=paper", "finetune.enabled=false"]) == ""


def test_taps_beyond_the_schedule_and_untapped_decoders_are_refused_up_front():
    s34 = ["extract.taps=[L14_s34,L15_s34]", "decoder.tap=L15_s34"]
    tiny = problems_of(s34)
    assert "extract: extract.taps=[L14_s34,L15_s34]: taps" in tiny and "backbone.sampler.num_steps=10" in tiny
    assert "backbone=wan2_1_vace_1_3b" in tiny  # the backbone those taps belong to
    assert problems_of([*REAL, *s34]) == ""
    untapped = problems_of(["decoder.tap=L3_s2"])
    assert "decoder.tap=L3_s2 is neither among the taps extract will cache" in untapped
    assert "extract.taps=[L15_s7,L3_s2]" in untapped


def test_every_problem_of_every_stage_is_named_at_once():
    message = problems_of(["finetune.phases.joint.kind=mesh", "encode.kinds=[skeleton]", "extract.datasets=[hot3d]"])
    assert "finetune.phases.joint.kind=mesh: encode.kinds=['skeleton']" in message
    assert "extract.datasets names ['hot3d']" in message


@pytest.mark.parametrize(
    "overrides",
    [
        [],
        ["dataset=demo_video"],
        ["dataset=mix", "paths.datasets.arctic=/a", "paths.datasets.hot3d=/h", *REAL],
        [*ARCTIC, *REAL, "decoder=paper", *MESH_ONLY],
    ],
)
def test_the_shipped_configs_pass(overrides):
    assert problems_of(overrides) == ""


def test_a_single_stage_checks_its_config_before_its_upstream(tmp_path, capsys):
    root = tmp_path / "run"
    code = run_job(load_config([f"paths.root={root}", "stage=extract", "extract.taps=[L15_s34]"]))
    err = capsys.readouterr().err
    assert code == 2 and "extract.taps=[L15_s34]" in err and "needs the output" not in err, err
    assert not root.exists()


def test_a_batch_the_workers_do_not_divide_is_refused_before_any_stage(tmp_path, capsys):
    root = tmp_path / "run"
    code = run_job(load_config([f"paths.root={root}", "train_decoder.num_workers=3"]))
    err = capsys.readouterr().err
    assert code == 2 and "train_decoder.num_workers=3" in err, err
    assert not root.exists()
