"""`infer.formats`: the library entry point's own rules and the check before any video. Through
the CLI (the motion files beside hands.parquet, exact to it) in tests/test_infer.py, on its bundle."""

from __future__ import annotations

import numpy as np
import pytest
from motion_fixtures import CAMERA, posed_table, synthetic_models

from vidihand.motion import write_motion_files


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
