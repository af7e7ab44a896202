"""`experiment=vidihand_paper` end to end at fixture scale: the four datasets in their released
layouts (written by the sources' own fixture writers, tests/test_source_*.py), tiny models, the
CPU, every stage through the real CLI.

What the run must show: Stage 1a trained on EgoDex segments only; Stage 1b on ARCTIC and HOT3D
only, drawn in the preset's proportion 0.283 / 0.717; the decoder never saw a HOI4D or EgoDex
segment; the evaluation has one block per test dataset (ARCTIC, HOT3D, HOI4D); a rerun of the
same command does nothing (every stage complete and skipped, no file of the run tree rewritten).
Only the scale is overridden (segment length, frame height, step counts, taps of the 10-step tiny
backbone, worker counts and GPU switches); the datasets, their roles and the weights are the
preset's.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers import run_cli
from test_source_arctic import write_meta
from test_source_arctic import write_sequence as write_arctic_sequence
from test_source_egodex import write_episode
from test_source_hoi4d import GOOD as HOI4D_SEQUENCES
from test_source_hoi4d import write_sequence as write_hoi4d_sequence
from test_source_hot3d import make_scene, write_clip

from vidihand.hands.mano import load_mano_pickle
from vidihand.hands.synthetic import write_synthetic_mano

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

T = 5  # frames per segment (4k+1), every dataset
TAP = "L15_s7"  # τ = 0.7 of the tiny backbone's 10 steps (the paper's L15_s34 of 50)
MESH_WEIGHTS = {"arctic": 0.283, "hot3d": 0.717}


def write_four_datasets(base: Path) -> dict[str, Path]:
    """Tiny ARCTIC, HOT3D, HOI4D and EgoDex releases and one MANO folder; {name: root}."""
    mano = write_synthetic_mano(base / "mano", seed=2)
    raw = {s: load_mano_pickle(mano / f"MANO_{s.upper()}.pkl") for s in ("left", "right")}
    roots = {name: base / name for name in ("arctic", "hot3d", "hoi4d", "egodex")}
    # ARCTIC: s01 is train, s05 (the official val list) is our test; 32 rows, trim 10 → 2 segments each.
    write_meta(roots["arctic"], {"s01": 1, "s05": 1})
    write_arctic_sequence(roots["arctic"], raw, "s01", "box_grab_01", 32, seed=1)
    write_arctic_sequence(roots["arctic"], raw, "s05", "box_use_01", 32, seed=2)
    # HOT3D: four clips of two segments; half of them test (test_fraction below).
    for i in range(1, 5):
        write_clip(roots["hot3d"] / "train_aria" / f"clip-{i:06d}.tar", make_scene(i, 2 * T + 1, mano))
    # HOI4D: two sequences of 12 frames, 2 segments each, all test.
    for i, (name, labels) in enumerate(HOI4D_SEQUENCES.items()):
        write_hoi4d_sequence(roots["hoi4d"], raw, name, 12, labels, seed=i)
    # EgoDex: two episodes of two segments, all train.
    for i in range(2):
        write_episode(roots["egodex"] / "part1" / "basic_pick_place", i, 2 * T + 1, seed=i, K=None)
    return {**roots, "mano": mano}


def scale(data: dict[str, Path], root: Path) -> list[str]:
    """The preset plus the roots, and the fixture's scale: nothing about datasets or their roles."""
    parts = ("egodex", "arctic", "hot3d", "hoi4d")
    return [
        "experiment=vidihand_paper",
        *[f"paths.datasets.{name}={data[name]}" for name in parts],
        f"hand_model.path={data['mano']}",
        f"paths.root={root}",
        # tiny models on the CPU
        "backbone=tiny",
        "decoder=tiny",
        f"extract.taps=[{TAP}]",
        f"decoder.tap={TAP}",
        *[f"dataset.parts.{name}.segment.num_frames={T}" for name in parts],
        *[f"dataset.parts.{name}.preprocess.height=64" for name in parts],
        "dataset.parts.hot3d.kwargs.test_fraction=0.5",
        "dataset.parts.hot3d.kwargs.split_by=clip",
        "dataset.parts.hot3d.kwargs.split_seed=3",
        "finetune.phases.joint.steps=2",
        "finetune.phases.mesh.steps=6",
        *[
            f"finetune.phases.{p}.{k}={v}"
            for p in ("joint", "mesh")
            for k, v in (("batch_size", 1), ("warmup_steps", 1))
        ],
        *[f"finetune.phases.{p}.checkpoint_every=2" for p in ("joint", "mesh")],
        "decoder.train.steps=4",
        "decoder.train.batch_size=1",
        "decoder.train.warmup_steps=1",
        "evaluate.qualitative.count=0",
        # the preset's GPU switches off, one worker each
        "finetune.phase_workers.joint=1",
        "finetune.phase_workers.mesh=1",
        "finetune.use_gpu=false",
        "train_decoder.num_workers=1",
        "train_decoder.use_gpu=false",
        *[
            f"{stage}.{k}={v}"
            for stage in ("encode", "extract", "predict")
            for k, v in (("num_actors", 1), ("num_gpus", 0))
        ],
    ]


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """(size, mtime_ns) of every file of the run tree but Hydra's logs."""
    return {
        str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns)
        for p in root.rglob("*")
        if p.is_file() and "logs" not in p.relative_to(root).parts
    }


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("paper")
    data = write_four_datasets(base)
    root = base / "run"
    args = scale(data, root)
    result = run_cli("run", *args, cwd=base, timeout=3600)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    return {"root": root, "args": args, "base": base, "result": result}


def test_stage_1a_saw_only_egodex_and_1b_only_arctic_and_hot3d_in_proportion(paper_run):
    from pipeline.config import load_config
    from vidihand.finetune.data import LatentBatches
    from vidihand.finetune.settings import PhaseSettings

    finetune = paper_run["root"] / "finetune"
    joint = json.loads((finetune / "joint" / "result.json").read_text())
    mesh = json.loads((finetune / "mesh" / "result.json").read_text())
    assert joint["datasets_drawn"] == {"egodex": 2}  # 2 steps x 1 segment
    assert set(mesh["datasets_drawn"]) <= {"arctic", "hot3d"} and sum(mesh["datasets_drawn"].values()) == 6
    # The proportion: Stage 1b's own sampler over this run's latent cache, replayed for many steps.
    cfg = load_config(paper_run["args"])
    settings = PhaseSettings.from_dict(cfg["finetune"]["phases"]["mesh"])
    assert settings.dataset_weights == MESH_WEIGHTS  # the preset's, not overridden
    drawn = LatentBatches(finetune.parent / "latents", settings).drawn(4000)
    assert set(drawn) == {"arctic", "hot3d"}
    assert drawn["arctic"] / 4000 == pytest.approx(0.283, abs=0.025)  # 4000 draws: sd 0.007


def test_the_decoder_never_saw_hoi4d_or_egodex(paper_run):
    root = paper_run["root"]
    result = json.loads((root / "decoders" / TAP / "result.json").read_text())
    assert set(result["datasets_drawn"]) <= {"arctic", "hot3d"} and sum(result["datasets_drawn"].values()) == 4
    import pyarrow.parquet as pq

    features = pq.read_table(root / "features" / "index.parquet").to_pylist()
    cameras = {c["segment_id"]: c for c in pq.read_table(root / "segments" / "cameras.parquet").to_pylist()}
    extracted = {cameras[f["segment_id"]]["dataset"] for f in features}
    assert extracted == {"arctic", "hot3d", "hoi4d"}  # EgoDex is Stage 1a only
    assert {c["split"] for c in cameras.values() if c["dataset"] == "hoi4d"} == {"test"}


def test_evaluation_has_one_block_per_test_dataset(paper_run):
    metrics = json.loads((paper_run["root"] / "evaluation" / TAP / "metrics.json").read_text())
    assert sorted(metrics["datasets"]) == ["arctic", "hoi4d", "hot3d"]
    for name, block in metrics["datasets"].items():
        assert block["tp"] + block["fn"] > 0, name  # each block scored that dataset's ground-truth hands


def test_a_rerun_does_nothing(paper_run):
    root = paper_run["root"]
    before = snapshot(root)
    result = run_cli("run", *paper_run["args"], cwd=paper_run["base"], timeout=1800)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    skipped = [line for line in result.stdout.splitlines() if line.endswith("complete, skipped")]
    assert len(skipped) >= 9, (
        result.stdout
    )  # decode render encode finetune extract train_decoder predict evaluate export
    assert snapshot(root) == before


def test_an_ablation_sweep_runs_on_the_main_runs_stage_1b(paper_run, tmp_path):
    """`-m experiment=ablation_layer`: one job per tap in one run tree, the main run's Stage-1b VACE
    branch applied, the decoders on ARCTIC alone. The sweep's taps are the tiny backbone's (the
    command line's value of the swept key replaces the preset's)."""
    root, base = tmp_path / "ablation", paper_run["base"]
    taps = ["L8_s7", TAP]
    result = run_cli(
        "run",
        "-m",
        "experiment=ablation_layer",
        f"paths.datasets.arctic={base / 'arctic'}",
        f"hand_model.path={base / 'mano'}",
        f"paths.root={root}",
        f"extract.vace_checkpoint={paper_run['root'] / 'finetune' / 'mesh' / 'vace.safetensors'}",
        "backbone=tiny",
        "decoder=tiny",
        f"extract.taps=[{','.join(taps)}]",
        f"decoder.tap={','.join(taps)}",
        f"dataset.segment.num_frames={T}",
        "dataset.preprocess.height=64",
        "decoder.train.steps=2",
        "decoder.train.batch_size=1",
        "decoder.train.warmup_steps=1",
        "evaluate.qualitative.count=0",
        "train_decoder.num_workers=1",
        "train_decoder.use_gpu=false",
        *[f"{stage}.{k}={v}" for stage in ("extract", "predict") for k, v in (("num_actors", 1), ("num_gpus", 0))],
        cwd=base,
        timeout=3600,
    )
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    assert not (root / "finetune").exists()  # Stage 1b is the main run's, not trained again
    for tap in taps:
        drawn = json.loads((root / "decoders" / tap / "result.json").read_text())["datasets_drawn"]
        assert drawn == {"arctic": 2}, tap  # 2 steps x 1 segment, ARCTIC alone
        assert (root / "evaluation" / tap / "metrics.json").exists()
