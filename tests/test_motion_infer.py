"""`infer.formats` through the CLI: the motion files beside hands.parquet, exact to it; the default writes
nothing new and the same hands.parquet; and the library entry point's own rules."""

from __future__ import annotations

import json

import numpy as np
import pygltflib as gl
import pytest
from helpers import run_cli, with_overrides
from motion_fixtures import CAMERA, evaluate_mesh, node_named, posed_table, synthetic_models, table_rows
from trees import TREE, copy_tree

from cache_schema import tables
from vidihand.motion import write_motion_files
from vidihand.motion.bvh import read_bvh
from vidihand.motion.skeleton import OPENCV_TO_YUP

# The session tree (tests/trees.py) with a two-step decoder on L15_s2.
SMALL = with_overrides(TREE, "decoder.train.steps=2")


def test_write_motion_files_writes_what_is_asked_and_refuses_unknown_formats(tmp_path):
    models = synthetic_models(tmp_path / "mano")
    table = posed_table(models, 4, seed=8, times=np.arange(4) / 30.0)
    assert write_motion_files(table, CAMERA, tmp_path / "none", ["parquet"], models) == []
    assert not (tmp_path / "none").exists()
    written = write_motion_files(table, CAMERA, tmp_path / "all", ["parquet", "glb", "bvh", "npz"], models)
    assert written == ["hands.glb", "hands_left.bvh", "hands_right.bvh", "hands.npz"]
    assert sorted(p.name for p in (tmp_path / "all").iterdir()) == sorted(written)
    with pytest.raises(
        ValueError, match=r"formats \['obj'\] unknown; allowed: \['parquet', 'glb', 'bvh', 'npz', 'fbx'\]"
    ):
        write_motion_files(table, CAMERA, tmp_path / "bad", ["glb", "obj"], models)


@pytest.mark.slow
def test_infer_formats_write_motion_files_that_match_hands_parquet(extracted_tree, tmp_path_factory):
    import cv2

    root = copy_tree(extracted_tree, tmp_path_factory.mktemp("motion"))
    for stages in (["stage=train_decoder"], ["stage=export"]):
        result = run_cli("run", *stages, f"paths.root={root}", *SMALL)
        assert result.returncode == 0, " ".join(stages) + result.stdout + result.stderr[-3000:]
    clips = tmp_path_factory.mktemp("clips")
    folder = clips / "walk"
    folder.mkdir()
    y, x = np.mgrid[0:64, 0:96]
    for i in range(12):
        frame = (127 + 100 * np.sin(2 * np.pi * (x + 3 * i) / 96)[..., None] * np.ones(3)).astype(np.uint8)
        cv2.imwrite(str(folder / f"{i:03d}.png"), frame + (y[..., None] % 7).astype(np.uint8))
    plain, motion = tmp_path_factory.mktemp("plain"), tmp_path_factory.mktemp("formats")
    common = ("run", "stage=infer", f"infer.inputs=[{clips}]", f"paths.root={root}", "infer.overlay=false", *SMALL)
    for out, extra in ((plain, []), (motion, ["infer.formats=[parquet,glb,bvh,npz]", "infer.score_threshold=0.0"])):
        result = run_cli(*common, f"infer.output={out}", *extra)
        assert result.returncode == 0, result.stdout + result.stderr[-3000:]

    # The default asks for nothing more: the same table, no motion files
    assert sorted(p.name for p in (plain / "walk").iterdir() if p.is_file()) == ["hands.parquet", "summary.json"]
    assert (plain / "walk" / "hands.parquet").read_bytes() == (motion / "walk" / "hands.parquet").read_bytes()
    video = motion / "walk"
    for name in ("hands.glb", "hands_left.bvh", "hands_right.bvh", "hands.npz"):
        assert (video / name).is_file(), name

    # Each file is the table's hands
    table = tables.read_parquet(video / "hands.parquet")
    vertices = tables.hand_array(table, "vertices")
    doc = gl.GLTF2().load(str(video / "hands.glb"))
    summary = json.loads((video / "summary.json").read_text())
    assert doc.cameras[0].extras["fx"] == pytest.approx(summary["intrinsics"]["fx"])
    npz = np.load(video / "hands.npz")
    np.testing.assert_allclose(npz["times"], np.arange(12) / 30.0)  # frames_fps of a folder of frames
    worst = 0.0
    for side in ("left", "right"):
        rows = table_rows(table, side)
        for frame in (0, 5, 11):
            got = evaluate_mesh(doc, node_named(doc, f"{side}_hand"), frame)
            worst = max(worst, np.abs(got - vertices[rows[frame]] @ OPENCV_TO_YUP.T).max())
        bvh = read_bvh(video / f"hands_{side}.bvh")
        wrist = bvh.positions(0) @ OPENCV_TO_YUP.T
        np.testing.assert_allclose(wrist, tables.hand_array(table, "joints3d")[list(rows.values()), 0], atol=1e-6)
        assert npz[f"{side}_present"].all()  # score_threshold=0: every predicted hand counts
    assert worst < 1e-4, f"glb vs hands.parquet: {worst * 1000:.4f} mm"


def test_infer_refuses_formats_it_cannot_write_before_any_video(monkeypatch):
    import importlib.util

    import stages  # noqa: F401 — registers the stages (pipeline/__main__.py does it for the CLI)
    from pipeline.config import load_config
    from pipeline.context import RunContext
    from pipeline.stage import PipelineError, check_config, get_stage

    def problems(*overrides):
        try:
            check_config([get_stage("infer")], RunContext(load_config(["stage=infer", *overrides])), inputs=False)
        except PipelineError as exc:
            return str(exc)
        return ""

    assert problems() == ""  # the default, [parquet]
    assert "infer.formats ['obj'] unknown; allowed: ['parquet', 'glb', 'bvh', 'npz', 'fbx']" in problems(
        "infer.formats=[parquet,obj]"
    )
    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "bpy" else real_find_spec(name, *a)
    )
    message = problems("infer.formats=[parquet,glb,fbx]")
    assert "asks for fbx" in message and "pip install 'vidihand[blender]'" in message
