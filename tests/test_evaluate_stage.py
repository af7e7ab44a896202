"""The evaluate stage through the CLI on explicit tables (any method's predictions)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from helpers import cameras, run_cli

import stages  # noqa: F401 — registers the stages (run_job runs them in this process)
from cache_schema import tables
from vidihand.hands.mano import load_hand_models
from vidihand.hands.synthetic import write_synthetic_mano


def _write_case(folder, mano, segments):
    """cameras.parquet, gt.parquet (two flat hands per frame, 5 frames per segment) and pred.parquet
    (perfect but for the right hand of frame 4 in the first segment) for `segments`: (dataset, id)."""
    models = load_hand_models(mano)
    assert all(sid.startswith(f"{dataset}/") for dataset, sid in segments)  # the id names its dataset
    cams = cameras([sid for _, sid in segments], width=160, height=128, fx=150, sequence="s")
    rows = {
        k: [] for k in ("segment_id", "frame", "side", "joints3d", "vertices", "global_orient", "hand_pose", "betas")
    }
    for _, sid in segments:
        for frame in range(5):
            for side, x in (("left", -0.08), ("right", 0.08)):
                out = models[side](
                    torch.eye(3)[None].double(), torch.eye(3).expand(1, 15, 3, 3).double(), torch.zeros(1, 10).double()
                )
                transl = np.array([x, 0.0, 0.5 + 0.01 * frame])
                rows["segment_id"].append(sid)
                rows["frame"].append(frame)
                rows["side"].append(side)
                rows["joints3d"].append(out.joints[0].numpy() + transl)
                rows["vertices"].append(out.vertices[0].numpy() + transl)
                rows["global_orient"].append(np.eye(3))
                rows["hand_pose"].append(np.tile(np.eye(3), (15, 1, 1)))
                rows["betas"].append(np.zeros(10))
    gt = tables.hands_table(**rows)
    tables.write_table(cams, folder / "cameras.parquet")
    tables.write_table(gt, folder / "gt.parquet")
    # A method that misses the right hand in frame 4 of the first segment and is otherwise perfect.
    first = segments[0][1]
    keep = [
        i
        for i in range(gt.num_rows)
        if not (rows["segment_id"][i] == first and rows["frame"][i] == 4 and rows["side"][i] == "right")
    ]
    tables.write_table(gt.take(keep), folder / "pred.parquet")
    return folder, mano


@pytest.fixture(scope="module")
def scored_case(tmp_path_factory):
    folder = tmp_path_factory.mktemp("eval")
    return _write_case(folder, write_synthetic_mano(folder / "mano", seed=0), [("synthetic", "synthetic/s/000000")])


@pytest.fixture(scope="module")
def mixed_case(tmp_path_factory):
    folder = tmp_path_factory.mktemp("mix")
    segments = [("arctic", "arctic/s1/s/000000"), ("hot3d", "hot3d/s/000000")]
    return _write_case(folder, write_synthetic_mano(folder / "mano", seed=0), segments)


def _args(folder, mano, pred="pred.parquet", *extra):
    return [
        "run",
        "stage=evaluate",
        f"evaluate.ground_truth={folder / 'gt.parquet'}",
        f"evaluate.predictions={folder / pred}",
        f"evaluate.cameras={folder / 'cameras.parquet'}",
        "hand_model=mano",
        f"hand_model.path={mano}",
        f"evaluate.output={folder / 'out'}",
        f"paths.root={folder / 'runs'}",
        *extra,
    ]


def test_scores_any_methods_table_and_writes_the_report(scored_case):
    folder, mano = scored_case
    result = run_cli(*_args(folder, mano, "pred.parquet", "evaluate.dataset_name=arctic"), timeout=1200)
    assert result.returncode == 0, result.stderr
    metrics = json.loads((folder / "out" / "metrics.json").read_text())
    assert (metrics["tp"], metrics["fn"], metrics["fp"], metrics["frames"]) == (9, 1, 0, 5)
    assert metrics["recall"] == pytest.approx(0.9) and metrics["precision"] == 1.0
    assert metrics["facc"] == pytest.approx(4 / 5)
    assert metrics["per_side"]["left"]["f1"] == 1.0
    # The one FN is charged the canonical placeholder: its wrist is at the camera origin.
    ct_missed = np.linalg.norm([0.08, 0.0, 0.54])
    assert metrics["ct_p"] == pytest.approx(ct_missed / 10, rel=1e-5)
    report = (folder / "out" / "report.md").read_text()
    assert "published" in report and "ViDiHand" in report
    assert sorted(p.name for p in (folder / "out").glob("*.png"))


def test_bad_prediction_table_is_a_clear_error(scored_case):
    folder, mano = scored_case
    bad = tables.read_hands(folder / "pred.parquet")
    sides = bad.column("side").to_pylist()
    sides[3] = "middle"
    bad = bad.set_column(bad.schema.get_field_index("side"), "side", [sides])
    tables.write_table(bad, folder / "bad.parquet")
    result = run_cli(*_args(folder, mano, "bad.parquet"))
    assert result.returncode == 2
    assert "bad.parquet: row 3" in result.stderr and "unknown side 'middle'" in result.stderr


def test_compares_other_methods_beside_ours(scored_case):
    folder, mano = scored_case
    out = folder / "compared"
    result = run_cli(
        *_args(
            folder, mano, "pred.parquet", f"evaluate.output={out}", f"+evaluate.compare.Oracle={folder / 'gt.parquet'}"
        )
    )
    assert result.returncode == 0, result.stderr
    comparison = json.loads((out / "comparison.json").read_text())
    ours, oracle = comparison["metrics"]["ViDiHand (ours)"], comparison["metrics"]["Oracle"]
    assert (ours["tp"], ours["fn"]) == (9, 1) and (oracle["tp"], oracle["fn"], oracle["fp"]) == (10, 0, 0)
    assert comparison["per_side_f1"]["Oracle"] == {"left": 1.0, "right": 1.0, "total": 1.0}
    (pair,) = comparison["co_predicted"]
    assert (pair["a"], pair["b"], pair["samples"]) == ("Oracle", "ViDiHand (ours)", 9)
    assert pair["a_metrics"]["mpjpe"] == pytest.approx(0.0, abs=1e-6) == pair["b_metrics"]["mpjpe"]
    assert "Oracle" in (out / "comparison.md").read_text()
    # Our own metrics are the same as without the comparison.
    assert json.loads((out / "metrics.json").read_text())["tp"] == 9


def test_a_mix_run_reports_each_dataset_beside_its_published_rows_and_the_floor(mixed_case):
    folder, mano = mixed_case
    result = run_cli(*_args(folder, mano, "pred.parquet", "evaluate.dataset_name=mix"), timeout=1200)
    assert result.returncode == 0, result.stderr
    metrics = json.loads((folder / "out" / "metrics.json").read_text())
    assert (metrics["tp"], metrics["fn"]) == (19, 1)  # pooled
    arctic, hot3d = metrics["datasets"]["arctic"], metrics["datasets"]["hot3d"]
    assert (arctic["tp"], arctic["fn"], arctic["per_side"]["right"]["fn"]) == (9, 1, 1)
    assert (hot3d["tp"], hot3d["fn"], hot3d["f1"]) == (10, 0, 1.0)
    assert arctic["reference_all_miss"]["tp"] == 0 and arctic["reference_all_miss"]["fn"] == 10
    assert arctic["published"]["rows"]["WiLoR"]["f1"] == 0.974
    assert hot3d["published"]["per_side_f1"]["ViDiHand"]["left"] == 0.981
    report = (folder / "out" / "report.md").read_text()
    assert "## Main metrics (pooled over every dataset)" in report
    arctic_md = report.split("## Dataset: arctic")[1].split("## Dataset: hot3d")[0]
    assert "| WiLoR | published (paper) | 0.919 |" in arctic_md and "| all-miss floor |" in arctic_md
    assert "| **ViDiHand (ours)** | this run | right | 0.800 |" in arctic_md  # 4 of 5 right hands
    assert "0.948" in report.split("## Dataset: hot3d")[1]  # HOT3D's published ViDiHand FAcc
    assert (folder / "out" / "metrics_bars_arctic.png").is_file()
    assert (folder / "out" / "metrics_bars_hot3d.png").is_file()

    # evaluate.datasets keeps one; the metrics are then that dataset's alone.
    only = run_cli(
        *_args(folder, mano, "pred.parquet", f"evaluate.output={folder / 'only'}", "evaluate.datasets=[hot3d]"),
        timeout=1200,
    )
    assert only.returncode == 0, only.stderr
    alone = json.loads((folder / "only" / "metrics.json").read_text())
    assert (alone["tp"], alone["fn"]) == (10, 0) and "datasets" not in alone
    unknown = run_cli(*_args(folder, mano, "pred.parquet", "evaluate.datasets=[egodex]"), timeout=1200)
    assert unknown.returncode == 2 and "evaluate.datasets names ['egodex']" in unknown.stderr


def test_scores_outside_0_1_and_frames_outside_the_segment_are_named_errors(scored_case):
    folder, mano = scored_case
    table = tables.read_hands(folder / "pred.parquet")
    scores = table.column("score").to_pylist()
    scores[2] = 3.5  # a logit or a percentage, not a probability
    tables.write_table(table.set_column(table.schema.get_field_index("score"), "score", [scores]), folder / "s.parquet")
    result = run_cli(*_args(folder, mano, "s.parquet"), timeout=1200)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "s.parquet: row 2 (segment synthetic/s/000000, frame 1, left): score 3.5 is outside [0, 1]" in result.stderr
    frames = table.column("frame").to_pylist()
    frames[0] = 5  # the segment has frames 0..4
    tables.write_table(table.set_column(table.schema.get_field_index("frame"), "frame", [frames]), folder / "f.parquet")
    result = run_cli(*_args(folder, mano, "f.parquet"), timeout=1200)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "f.parquet: row 0" in result.stderr and "frame 5 is outside 0…4 of its segment" in result.stderr


def test_explicit_tables_are_scored_on_evaluate_split_when_it_is_set(tmp_path, capsys):
    """The segment store's tables hold every split: with `evaluate.split=test` only the test
    segments are scored (a method predicting the test split is not charged the train split's
    hands as misses); left unset, every segment of `evaluate.cameras` is scored, as before."""
    import pyarrow as pa
    import pyarrow.compute as pc

    from pipeline.cli import run_job
    from pipeline.config import load_config

    segments = [("synthetic", "synthetic/s/000000"), ("synthetic", "synthetic/s/000005")]
    folder, mano = _write_case(tmp_path, write_synthetic_mano(tmp_path / "mano", seed=0), segments)
    cams = tables.read_cameras(folder / "cameras.parquet")
    split = pa.array(["test", "train"])
    tables.write_table(
        cams.set_column(cams.schema.get_field_index("split"), "split", split), folder / "cameras.parquet"
    )
    pred = tables.read_hands(folder / "pred.parquet")
    tables.write_table(pred.filter(pc.equal(pred.column("segment_id"), "synthetic/s/000000")), folder / "pred.parquet")

    def score(*extra):
        assert run_job(load_config(_args(folder, mano, "pred.parquet", *extra)[1:])) == 0, capsys.readouterr().err
        metrics = json.loads((folder / "out" / "metrics.json").read_text())
        return metrics["tp"], metrics["fn"], metrics["frames"]

    assert score("evaluate.split=test") == (9, 1, 5)
    assert score() == (9, 11, 10)  # the train segment's 10 hands are misses


def test_panels_and_a_recording_of_the_split_beside_a_compared_method(tmp_path, capsys):
    """In process: `evaluate.qualitative` draws one panel per chosen frame (ground truth, ours, the
    compared method) listed in report.md with a contact sheet; `evaluate.recording=true` writes an .rrd
    whose timeline, meshes and pinholes are the run's (read back with rerun's own reader)."""
    pytest.importorskip("rerun", reason="the recording needs the rerun-sdk (pip install 'vidihand[viewer]')")
    from rerun.chunk import RrdReader

    from pipeline.cli import run_job
    from pipeline.config import load_config
    from pipeline.context import RunContext
    from pipeline.stage import get_stage

    segments = [("synthetic", "synthetic/s/000000"), ("synthetic", "synthetic/s/000005")]
    folder, mano = _write_case(tmp_path, write_synthetic_mano(tmp_path / "mano", seed=0), segments)
    gt = tables.read_hands(folder / "gt.parquet")
    # A baseline that misses the left hand of frame 2 in the second segment, where ours is perfect.
    miss = [
        i
        for i, (s, f, side) in enumerate(zip(*(gt.column(c).to_pylist() for c in ("segment_id", "frame", "side"))))
        if (s, f, side) == ("synthetic/s/000005", 2, "left")
    ]
    tables.write_table(gt.take([i for i in range(gt.num_rows) if i not in miss]), folder / "base.parquet")
    extra = [
        f"+evaluate.compare.Baseline={folder / 'base.parquet'}",
        "evaluate.qualitative.count=2",
        "evaluate.qualitative.cell_height=96",
        "evaluate.recording=true",
    ]
    cfg = load_config(_args(folder, mano, "pred.parquet", *extra)[1:])
    assert run_job(cfg) == 0, capsys.readouterr().err
    out = folder / "out"
    stage = get_stage("evaluate")
    assert stage.status(RunContext(cfg)).state == "complete"
    (out / "recording.rrd").rename(out / "kept.rrd")  # a recording asked for and absent: not complete
    assert stage.status(RunContext(cfg)).state == "partial"
    (out / "kept.rrd").rename(out / "recording.rrd")
    report = (out / "report.md").read_text()
    assert "## Qualitative panels" in report and "(qualitative/contact_sheet.png)" in report
    # The rule: first the frame where ours detects what the baseline misses, then the other segment's middle.
    assert "| 1 | synthetic/s/000005 | 2 | 2 on-screen hand(s), ours detects 2, 1 of them missed" in report
    assert "| 2 | synthetic/s/000000 | 2 |" in report
    panels = sorted((out / "qualitative").glob("0*.png"))
    assert [p.name for p in panels] == ["01_synthetic_s_000005_f00002.png", "02_synthetic_s_000000_f00002.png"]
    assert (out / "qualitative" / "contact_sheet.png").is_file()
    assert "## 3D recording" in report and "`rerun recording.rrd`" in report

    cams = tables.read_cameras(folder / "cameras.parquet").to_pylist()
    by_entity: dict[str, list] = {}
    for chunk in RrdReader(out / "recording.rrd").stream().to_chunks():
        by_entity.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())

    def column(entity, name):
        return [v for b in by_entity[entity] if name in b.schema.names for v in b.column(name).to_pylist()]

    assert {"/world/hands/ground\\ truth/left/mesh", "/world/hands/Baseline/right/joints"} <= set(by_entity)
    assert "/plots/epe_px/ViDiHand\\ \\(ours\\)/left" in by_entity  # per-frame errors of the TP hands
    assert sorted(column("/world/hands/ground\\ truth/left/mesh", "frame")) == list(range(10))  # 2 x 5 frames
    verts = column("/world/hands/Baseline/left/mesh", "Mesh3D:vertex_positions")
    assert len([v for v in verts if v]) == 9 and {len(v) for v in verts if v} == {778}  # the miss is not drawn
    assert {len(f) for f in column("/world/hands/Baseline/left/mesh", "Mesh3D:triangle_indices") if f} == {1538}
    pinholes = column("/world/camera", "Pinhole:image_from_camera")
    assert len(pinholes) == len(cams)  # one per segment, at its first frame; column-major 3x3, float32
    for (pinhole,), c in zip(pinholes, cams):
        assert pinhole == pytest.approx([c["fx"], 0.0, 0.0, 0.0, c["fy"], 0.0, c["cx"], c["cy"], 1.0], rel=1e-6)


def test_a_joints_only_table_is_scored_on_the_metrics_its_joints_give(tmp_path, capsys):
    """In process: a predictions file with joints only (no vertices, rotations or shape columns) is
    scored; metrics.json and report.md say GO-p is not available for this method, and every other
    metric equals the full table's (its joints are the full table's)."""
    from pipeline.cli import run_job
    from pipeline.config import load_config
    from vidihand.evaluation.metrics import evaluate

    folder, mano = _write_case(
        tmp_path, write_synthetic_mano(tmp_path / "mano", seed=0), [("synthetic", "synthetic/s/000000")]
    )
    full = tables.read_hands(folder / "pred.parquet")
    tables.write_table(full.select(["segment_id", "frame", "side", "score", "joints3d"]), folder / "joints.parquet")
    cams = tables.read_cameras(folder / "cameras.parquet")
    a = evaluate(tables.read_hands(folder / "gt.parquet"), full, cams, load_hand_models(mano))
    assert run_job(load_config(_args(folder, mano, "joints.parquet")[1:])) == 0, capsys.readouterr().err
    b = json.loads((folder / "out" / "metrics.json").read_text())
    assert b["go_p"] == "not available for this method" and a["go_p"] is not None
    assert b["matching_box"] == "joints" and b["unavailable"] == {
        "go_p": "the predicted wrist rotation (global_orient)"
    }
    for key in ("facc", "recall", "f1", "mpjpe_p", "pa_mpjpe_p", "epe_p", "ct_p", "jitter", "tp", "fn", "fp"):
        assert b[key] == pytest.approx(a[key], rel=1e-9), key
    report = (folder / "out" / "report.md").read_text()
    assert "not available for this method" in report and "matched by the box of its 21 projected joints" in report
    assert "go_p=not-available" in capsys.readouterr().out


def _shift_left(table, first_frame: int, d: np.ndarray):
    """`table` with the left hands of frames ≥ first_frame moved by d (joints and mesh, camera frame)."""
    import pyarrow as pa

    rows = table.to_pylist()
    for r in rows:
        if r["side"] == "left" and r["frame"] >= first_frame:
            r["joints3d"] = (np.reshape(r["joints3d"], (-1, 3)) + d).reshape(-1).tolist()
            r["vertices"] = (np.reshape(r["vertices"], (-1, 3)) + d).reshape(-1).tolist()
    return pa.Table.from_pylist(rows, schema=tables.HANDS_SCHEMA)


def _moving_camera(segment_ids, frames: int = 5):
    """A camera_poses table: a camera turning and moving through the world, every frame of each segment."""
    from vidihand.hands.geometry import axis_angle_to_matrix

    ids, frame, poses = [], [], []
    for k, sid in enumerate(segment_ids):
        pose = np.tile(np.eye(4), (frames, 1, 1))
        pose[:, :3, :3] = axis_angle_to_matrix(np.linspace(0.1, 0.6, frames)[:, None] * [0.3, 1.0, -0.2 * k])
        pose[:, :3, 3] = np.array([1.0, -1.5, 0.2]) + 0.05 * np.arange(frames)[:, None]
        ids += [sid] * frames
        frame += list(range(frames))
        poses.append(pose)
    return tables.camera_poses_table(ids, frame, np.concatenate(poses))


def test_world_frame_metrics_are_reported_beside_the_camera_frame_ones(tmp_path, capsys):
    """In process: with a camera_poses table, metrics.json gains W-MPJPE and WA-MPJPE (pooled, per side)
    and report.md a "World frame" section. The prediction's left hand is 1 cm off from frame 2 on: its
    camera-frame MPJPE-p (root-relative) is 0, its W-MPJPE 1 cm on those 3 of 5 frames. Without poses
    the two are null and metrics.json, report.md and the printed line say why; a segment store's own
    camera_poses.parquet beside its hands.parquet is found without being named."""
    import shutil

    from cache_schema.segments import INDEX_SCHEMA
    from pipeline.cli import run_job
    from pipeline.config import load_config

    sid = "synthetic/s/000000"
    folder, mano = _write_case(tmp_path, write_synthetic_mano(tmp_path / "mano", seed=0), [("synthetic", sid)])
    tables.write_table(
        _shift_left(tables.read_hands(folder / "pred.parquet"), 2, [0.0, 0.01, 0.0]), folder / "w.parquet"
    )
    tables.write_table(_moving_camera([sid]), folder / "poses.parquet")

    def score(gt="gt.parquet", *extra):
        args = _args(folder, mano, "w.parquet", f"evaluate.ground_truth={folder / gt}", *extra)[1:]
        assert run_job(load_config(args)) == 0, capsys.readouterr().err
        return json.loads((folder / "out" / "metrics.json").read_text()), (folder / "out" / "report.md").read_text()

    metrics, report = score("gt.parquet", f"evaluate.camera_poses={folder / 'poses.parquet'}")
    assert (metrics["tp"], metrics["fn"]) == (9, 1) and metrics["mpjpe_p"] == pytest.approx(0.0, abs=1e-3)
    world = metrics["world"]
    assert metrics["w_mpjpe"] == world["w_mpjpe"] == pytest.approx(30.0 / 9, rel=1e-5)  # 3 frames x 10 mm of 9 TPs
    assert world["per_side"]["left"]["w_mpjpe"] == pytest.approx(6.0, rel=1e-5)
    assert world["per_side"]["right"]["w_mpjpe"] == pytest.approx(0.0, abs=1e-4)
    assert 0 < metrics["wa_mpjpe"] < metrics["w_mpjpe"]
    assert (world["hands"], world["windows"], world["window"], world["reason"]) == (9, 2, "segment", None)
    assert "## World frame" in report and "| **ViDiHand (ours)** | left | 6.000 |" in report
    assert "evaluate: world frame: w_mpjpe=3.333" in capsys.readouterr().out

    keys = {"w_mpjpe", "wa_mpjpe", "hands", "windows", "left_out", "per_side", "datasets_without_poses", "window"}
    assert set(world) == keys | {"reason"}

    metrics, report = score()  # explicit tables, no poses
    assert metrics["w_mpjpe"] is None and metrics["wa_mpjpe"] is None and set(metrics["world"]) == keys | {"reason"}
    assert "no camera poses given (evaluate.camera_poses" in metrics["world"]["reason"]
    assert "W-MPJPE and WA-MPJPE: not computed — no camera poses given" in report
    assert "w_mpjpe=n/a wa_mpjpe=n/a (no camera poses given" in capsys.readouterr().out

    store = folder / "segments"  # a segment store's tables: hands.parquet, cameras.parquet, camera_poses.parquet
    store.mkdir()
    shutil.copy(folder / "gt.parquet", store / "hands.parquet")
    tables.write_table(INDEX_SCHEMA.empty_table(), store / "index.parquet")  # what makes the folder a store
    metrics, _ = score("segments/hands.parquet")
    assert metrics["w_mpjpe"] is None and "decoded before they were stored" in metrics["world"]["reason"]
    shutil.copy(folder / "poses.parquet", store / "camera_poses.parquet")
    metrics, _ = score("segments/hands.parquet")
    assert metrics["w_mpjpe"] == pytest.approx(30.0 / 9, rel=1e-5)
