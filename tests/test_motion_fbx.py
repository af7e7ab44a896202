"""FBX through Blender (vidihand/motion/fbx.py, the `blender` extra): a clear message without bpy; with it,
Blender's import of our .glb is MANO and its FBX export re-imports."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from motion_fixtures import ABSENT, CAMERA, posed_table, synthetic_models, table_rows

from cache_schema import tables
from vidihand.motion import write_motion_files

HAVE_BPY = importlib.util.find_spec("bpy") is not None


@pytest.mark.skipif(HAVE_BPY, reason="bpy is installed: the message for its absence cannot be seen")
def test_fbx_without_blender_names_the_extra_and_writes_nothing(tmp_path):
    models = synthetic_models(tmp_path / "mano")
    table = posed_table(models, 3, seed=6, times=np.arange(3) / 30.0)
    out = tmp_path / "out"
    with pytest.raises(ImportError, match=r"pip install 'vidihand\[blender\]'"):
        write_motion_files(table, CAMERA, out, ["parquet", "glb", "fbx"], models)
    assert not out.exists()  # refused before any file


def _camera_frame_vertices(bpy, side: str) -> np.ndarray:
    """[778, 3] the evaluated mesh of `side` at the scene's current frame, in our camera frame."""
    depsgraph = bpy.context.evaluated_depsgraph_get()
    obj = next(o for o in bpy.context.scene.objects if o.type == "MESH" and o.name.startswith(f"{side}_hand"))
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    world = np.array([list(evaluated.matrix_world @ v.co) for v in mesh.vertices])
    evaluated.to_mesh_clear()
    # Blender is z up: (x, y, z)_blender = (x, −z, y)_glTF, and glTF = (x, −y, −z)_camera
    return np.stack([world[:, 0], -world[:, 2], world[:, 1]], axis=1)


def _worst_difference(bpy, table, first_frame: int) -> float:
    """The largest distance (m, per coordinate) of Blender's meshes from the table's vertices over every
    present hand, video frame k being Blender frame first_frame + k."""
    vertices = tables.hand_array(table, "vertices")
    worst = 0.0
    for k in range(int(np.max(table.column("frame"))) + 1):
        bpy.context.scene.frame_set(first_frame + k)
        for side in ("left", "right"):
            row = table_rows(table, side).get(k)
            if row is not None and k not in ABSENT[side]:
                worst = max(worst, float(np.abs(_camera_frame_vertices(bpy, side) - vertices[row]).max()))
    return worst


@pytest.mark.skipif(not HAVE_BPY, reason="bpy (pip install 'vidihand[blender]', ~370 MB) is not installed")
def test_blender_imports_the_glb_as_mano_at_a_fractional_frame_rate(tmp_path):
    """29.97 frames a second, the video starting 10 minutes in (float32 keyframe times a hair off their
    frames): every present hand of every frame is MANO, absent ones and the rate as the video's."""
    from vidihand.motion.fbx import import_glb

    models = synthetic_models(tmp_path / "mano")
    rate = 30000 / 1001
    table = posed_table(models, 8, seed=7, times=600.0 + np.arange(8) / rate)
    write_motion_files(table, CAMERA, tmp_path, ["glb"], models)
    bpy = import_glb(tmp_path / "hands.glb")
    scene = bpy.context.scene
    assert scene.render.fps / scene.render.fps_base == pytest.approx(rate, rel=1e-6)
    first = round(600.0 * rate)
    assert (scene.frame_start, scene.frame_end) == (first, first + 7)
    assert _worst_difference(bpy, table, first) < 1e-4  # 0.1 mm
    scene.frame_set(first + ABSENT["left"][0])  # the wrist scaled to 0 hides the whole hand
    assert np.ptp(_camera_frame_vertices(bpy, "left"), axis=0).max() < 1e-6


@pytest.mark.skipif(not HAVE_BPY, reason="bpy (pip install 'vidihand[blender]', ~370 MB) is not installed")
def test_blender_exports_fbx_that_reimports_as_mano(tmp_path):
    import bpy

    models = synthetic_models(tmp_path / "mano")
    table = posed_table(models, 8, seed=8, times=np.arange(8) / 24)
    out = tmp_path / "out"
    assert write_motion_files(table, CAMERA, out, ["glb", "fbx"], models) == ["hands.glb", "hands.fbx"]
    bpy.ops.wm.read_factory_settings(use_empty=True)
    # anim_offset: Blender's FBX importer starts the animation at frame 1 by default. An integer
    # rate: that importer maps FBX time to frames at the rounded rate (29.97 would drift).
    bpy.ops.import_scene.fbx(filepath=str(out / "hands.fbx"), anim_offset=0.0)
    meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    assert len(meshes) == 2 and all(len(o.data.vertices) == 778 for o in meshes)
    assert all(len(o.data.shape_keys.key_blocks) == 146 for o in meshes)  # the basis + 145 morph targets
    assert _worst_difference(bpy, table, 0) < 1e-4


@pytest.mark.skipif(not HAVE_BPY, reason="bpy (pip install 'vidihand[blender]', ~370 MB) is not installed")
@pytest.mark.parametrize("camera", [CAMERA, {**CAMERA, "fx": 480.0, "fy": 530.0, "cx": 345.0, "cy": 228.0}])
def test_blender_looks_through_the_video_camera(tmp_path, camera):
    """The imported scene's camera projects the hands where our overlay draws them: fx ≠ fy and an
    off-centre principal point included (glTF holds neither; `import_glb` sets them from the extras)."""
    from vidihand.hands.geometry import project_points
    from vidihand.motion.fbx import import_glb

    models = synthetic_models(tmp_path / "mano")
    table = posed_table(models, 3, seed=9, times=np.arange(3) / 30)
    write_motion_files(table, camera, tmp_path, ["glb"], models)
    bpy = import_glb(tmp_path / "hands.glb")
    from bpy_extras.object_utils import world_to_camera_view  # importable once bpy is

    scene = bpy.context.scene
    assert (scene.render.resolution_x, scene.render.resolution_y) == (camera["width"], camera["height"])
    scene.frame_set(1)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    K = tuple(camera[k] for k in ("fx", "fy", "cx", "cy"))
    for side in ("left", "right"):
        obj = next(o for o in scene.objects if o.type == "MESH" and o.name.startswith(f"{side}_hand"))
        evaluated = obj.evaluated_get(depsgraph)
        mesh = evaluated.to_mesh()
        ndc = np.array(
            [list(world_to_camera_view(scene, scene.camera, evaluated.matrix_world @ v.co)) for v in mesh.vertices]
        )
        evaluated.to_mesh_clear()
        pixels = np.stack([ndc[:, 0] * camera["width"], (1 - ndc[:, 1]) * camera["height"]], axis=1)
        expected = project_points(tables.hand_array(table, "vertices")[table_rows(table, side)[1]], K)
        assert np.abs(pixels - expected).max() < 0.01, side  # pixels
