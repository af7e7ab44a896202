"""The experiment presets (conf/experiment/*.yaml) compose, say what the paper says, and are checked
before any stage runs: every phase has its datasets, every dataset root exists and has its
release's layout, taps fit the schedule, batches divide the workers. A mistake is one exit 2
naming the key to change, with nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_preflight import problems_of

import stages  # noqa: F401 — registers the stages (run_job runs them in this process)
from pipeline.cli import run_job
from pipeline.config import CONF_DIR, load_config
from pipeline.context import RunContext
from pipeline.stage import PipelineError, check_config, dag_order

PRESETS = sorted(p.stem for p in (Path(CONF_DIR) / "experiment").glob("*.yaml"))
ABLATIONS = [p for p in PRESETS if p.startswith("ablation_")]
MODELS = ["hand_model.path=/models/mano", "backbone.path=/models/Wan2.1-VACE-1.3B-diffusers"]
ROOTS = [f"paths.datasets.{n}=/data/{n}" for n in ("egodex", "arctic", "hot3d", "hoi4d")]


def sweep_jobs(preset: str) -> list[list[str]]:
    """The override lists of the jobs `-m experiment=PRESET` runs: one per value of each of its
    `hydra.sweeper.params` (every preset sweeps one axis)."""
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        cfg = compose("config", overrides=[f"experiment={preset}", *MODELS], return_hydra_config=True)
    params = dict(cfg.hydra.sweeper.params or {})
    assert len(params) == 1, f"{preset}: sweeps {sorted(params)}"
    ((key, values),) = params.items()
    return [[f"experiment={preset}", f"{key}={v.strip()}"] for v in str(values).split(",")]


def checked(overrides: list[str]) -> tuple[dict, str]:
    """The composed config and check_config's message for stage=all without the inputs ('' when
    it passes): one composition for both."""
    cfg = load_config(overrides)
    try:
        check_config(dag_order(), RunContext(cfg), inputs=False)
    except PipelineError as exc:
        return cfg, str(exc)
    return cfg, ""


def test_the_presets_are_the_papers():
    assert {"vidihand_paper", "demo"} <= set(PRESETS)
    assert set(ABLATIONS) == {f"ablation_{a}" for a in ("layer", "step", "adaptation", "decoder", "loss")}


def test_vidihand_paper_gives_each_dataset_its_role():
    cfg = load_config(["experiment=vidihand_paper", *ROOTS, *MODELS])
    assert sorted(cfg["dataset"]["parts"]) == ["arctic", "egodex", "hoi4d", "hot3d"]
    assert {n: p["root"] for n, p in cfg["dataset"]["parts"].items()} == {
        n: f"/data/{n}" for n in cfg["dataset"]["parts"]
    }
    joint, mesh = cfg["finetune"]["phases"]["joint"], cfg["finetune"]["phases"]["mesh"]
    assert (joint["datasets"], joint["kind"], joint["steps"], joint["batch_size"]) == (
        ["egodex"],
        "skeleton",
        25000,
        32,
    )
    assert (mesh["datasets"], mesh["kind"], mesh["steps"], mesh["batch_size"]) == (
        ["arctic", "hot3d"],
        "mesh",
        10000,
        8,
    )
    assert mesh["dataset_weights"] == {"arctic": 0.283, "hot3d": 0.717} and mesh["init_from"] == "joint"
    assert cfg["finetune"]["phase_workers"] == {"joint": 32, "mesh": 8}
    assert cfg["extract"]["datasets"] == ["arctic", "hot3d", "hoi4d"] and cfg["extract"]["taps"] == ["L15_s34"]
    assert cfg["backbone"]["sampler"]["num_steps"] == 50 and cfg["decoder"]["tap"] == "L15_s34"
    train = cfg["decoder"]["train"]
    assert (train["steps"], train["batch_size"], train["lr"], train["dataset_weights"]) == (
        30000,
        16,
        2e-4,
        {"arctic": 0.283, "hot3d": 0.717},
    )
    assert cfg["predict"]["datasets"] == cfg["evaluate"]["datasets"] == ["arctic", "hot3d", "hoi4d"]
    assert cfg["dataset"]["parts"]["hoi4d"]["kwargs"]["split"] == "test"  # held out of every supervised stage
    assert cfg["dataset"]["parts"]["egodex"]["kwargs"]["split"] == "train"
    gpus = (cfg["finetune"]["use_gpu"], cfg["train_decoder"]["use_gpu"], cfg["encode"]["num_gpus"])
    assert gpus == (True, True, 1) and (cfg["extract"]["num_gpus"], cfg["predict"]["num_gpus"]) == (1, 1)
    assert checked(["experiment=vidihand_paper", *ROOTS, *MODELS])[1] == ""


def test_demo_is_what_make_demo_runs():
    assert load_config(["experiment=demo"]) == load_config([])
    assert "pipeline run experiment=demo" in (Path(CONF_DIR).parent / "Makefile").read_text()


@pytest.mark.parametrize("preset", ABLATIONS)
def test_every_job_of_every_ablation_sweep_composes_and_is_accepted(preset):
    jobs = sweep_jobs(preset)
    assert len(jobs) >= 4
    roots = {}
    for job in jobs:
        cfg, message = checked([*job, *ROOTS, *MODELS])
        assert message == "", job
        assert cfg["decoder"]["train"]["dataset_weights"] == {"arctic": 1.0}, job  # decoder on ARCTIC alone
        assert cfg["evaluate"]["datasets"] == ["arctic"], job
        roots.setdefault(cfg["paths"]["root"], []).append(job[-1])
    if preset in ("ablation_layer", "ablation_step"):
        assert len(roots) == 1  # one run tree: one feature cache, one decoder per tap
    else:
        assert len(roots) == len(jobs)  # a decoder folder holds one configuration: a tree per row


def test_the_mesh_overlay_control_trains_stage_1b_from_scratch_for_25k_steps():
    cfg = load_config(["experiment=ablation_adaptation", "+ablation/adaptation=mesh_overlay", *ROOTS, *MODELS])
    mesh = cfg["finetune"]["phases"]["mesh"]
    assert cfg["finetune"]["enabled"] and cfg["finetune"]["order"] == ["mesh"]
    assert (mesh["init_from"], mesh["steps"], mesh["datasets"]) == (None, 25000, ["arctic", "hot3d"])
    assert cfg["finetune"]["phase_workers"]["mesh"] == 8 and cfg["extract"]["vace_checkpoint"] is None
    joint_mesh = load_config(["experiment=ablation_adaptation", "+ablation/adaptation=joint_mesh", *ROOTS, *MODELS])
    assert joint_mesh["extract"]["vace_checkpoint"].endswith("runs/vidihand_paper/finetune/mesh/vace.safetensors")


# --------------------------------------------------------------------------- validation before work


def refusal(overrides: list[str]) -> str:
    """check_config's message for stage=all, the inputs (roots, files) included ('' when it passes)."""
    try:
        check_config(dag_order(), RunContext(load_config(overrides)))
    except PipelineError as exc:
        return str(exc)
    return ""


def releases(base: Path) -> dict[str, Path]:
    """The smallest folders each source's layout check accepts (no data: the check reads none)."""
    roots = {n: base / n for n in ("arctic", "hot3d", "hoi4d", "egodex")}
    for rel in ("arctic/raw_seqs", "arctic/images", "arctic/meta", "arctic/splits_json", "hot3d/train_aria"):
        (base / rel).mkdir(parents=True)
    (base / "arctic/meta/misc.json").write_text("{}")
    (base / "arctic/splits_json/protocol_p2.json").write_text("{}")
    (base / "hot3d/train_aria/clip-000001.tar").write_bytes(b"")
    for rel in ("hoi4d/handpose/refinehandpose_right", "hoi4d/camera_params", "egodex/part1/basic_pick_place"):
        (base / rel).mkdir(parents=True)
    (base / "egodex/part1/basic_pick_place/0.hdf5").write_bytes(b"")
    return roots


def test_unset_roots_are_named_by_their_one_spelling():
    message = problems_of(["experiment=vidihand_paper", *MODELS])
    for name in ("egodex", "arctic", "hot3d", "hoi4d"):
        assert f"decode: paths.datasets.{name} is not set: give the folder of the {name} release" in message


def test_roots_that_are_absent_or_not_a_release_are_refused_naming_the_key(tmp_path):
    roots = releases(tmp_path / "ok")
    good = [f"paths.datasets.{n}={p}" for n, p in roots.items()]
    assert refusal(["experiment=vidihand_paper", *good, *MODELS]) == ""
    empty = tmp_path / "empty"
    empty.mkdir()
    message = refusal(
        [
            "experiment=vidihand_paper",
            *good,
            f"paths.datasets.arctic={empty}",
            f"paths.datasets.hot3d={empty}",
            f"paths.datasets.hoi4d={tmp_path / 'nowhere'}",
            f"paths.datasets.egodex={roots['arctic']}",
            *MODELS,
        ]
    )
    assert "nothing was run" in message
    assert f"paths.datasets.arctic={empty}: {empty}: no raw_seqs/ folder here" in message
    assert f"paths.datasets.hot3d={empty}: {empty / 'train_aria'}: no such subset folder" in message
    assert f"paths.datasets.hoi4d={tmp_path / 'nowhere'}: {tmp_path / 'nowhere'}: no such folder" in message
    assert f"paths.datasets.egodex={roots['arctic']}: {roots['arctic']}: no <part>/<task>/N.hdf5 episode" in message
    (roots["arctic"] / "meta" / "misc.json").unlink()
    assert "missing meta/misc.json" in refusal(["experiment=vidihand_paper", *good, *MODELS])


def test_a_dataset_in_a_role_it_cannot_play_is_refused():
    base = ["experiment=vidihand_paper", *ROOTS, *MODELS]
    held_out = problems_of([*base, "finetune.phases.mesh.datasets=[arctic,hoi4d]"])
    assert "finetune.phases.mesh.datasets names hoi4d, whose segments are all test" in held_out
    train_only = problems_of([*base, "predict.datasets=[arctic,egodex]", "extract.datasets=[arctic,egodex]"])
    assert "predict.datasets names egodex, whose segments are all train" in train_only
    not_extracted = problems_of([*base, "evaluate.datasets=[egodex]"])
    assert "evaluate.datasets names ['egodex'], which this run will not hold" in not_extracted


def test_taps_and_batches_are_checked_before_work():
    base = ["experiment=vidihand_paper", *ROOTS, *MODELS]
    tiny = problems_of(["experiment=vidihand_paper", *ROOTS, MODELS[0], "backbone=tiny"])
    assert "extract.taps=[L15_s34]: taps" in tiny and "backbone.sampler.num_steps=10" in tiny
    with pytest.raises(PipelineError, match=r"finetune.phase_workers.mesh=3"):
        from pipeline.settings import validate

        validate(load_config([*base, "finetune.phase_workers.mesh=3"]))


def test_an_ablation_before_the_main_run_names_the_missing_stage_1b(tmp_path):
    roots = releases(tmp_path)
    message = refusal(
        [
            "experiment=ablation_layer",
            f"paths.datasets.arctic={roots['arctic']}",
            f"paths.root={tmp_path / 'r'}",
            *MODELS,
        ]
    )
    assert "extract.vace_checkpoint=" in message and "run experiment=vidihand_paper first" in message


def test_an_unset_model_folder_is_exit_2_not_a_traceback(tmp_path, capsys):
    with pytest.raises(PipelineError, match=r"hand_model.path is not set \(\?\?\?\)"):
        load_config(["experiment=vidihand_paper", *ROOTS])
    root = tmp_path / "run"
    code = run_job(load_config(["experiment=vidihand_paper", *MODELS, f"paths.root={root}"]))
    err = capsys.readouterr().err
    assert code == 2 and "paths.datasets.egodex is not set" in err, err
    assert not root.exists()


def test_datasets_drawn_counts_every_ranks_segments_in_the_weighted_proportion():
    from vidihand.data.sampler import GridBatchSampler
    from vidihand.training.batching import MicroBatchSampler, batch_plan, datasets_drawn

    datasets = ["arctic"] * 6 + ["hot3d"] * 14 + ["hoi4d"] * 5
    weights = {"arctic": 0.283, "hot3d": 0.717}  # hoi4d unnamed: never drawn

    def drawn(world: int, steps: int) -> dict:
        inner = GridBatchSampler(datasets, ["g"] * len(datasets), 2, seed=1, dataset_weights=weights, drop_last=True)
        return datasets_drawn(MicroBatchSampler(inner, batch_plan(2, world, None, None), 0), datasets, steps)

    many = drawn(1, 3000)
    assert set(many) == {"arctic", "hot3d"} and sum(many.values()) == 6000
    assert many["arctic"] / 6000 == pytest.approx(0.283, abs=0.025)  # 3000 batches: sd 0.008
    assert drawn(2, 7) == drawn(1, 7) and sum(drawn(2, 7).values()) == 14  # every rank's, whatever the workers
