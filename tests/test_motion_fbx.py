"""FBX through Blender (vidihand/motion/fbx.py, the `blender` extra): a clear message without bpy; with it,
Blender's import of our .glb is MANO and its FBX export re-imports."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from motion_fixtures import CAMERA, posed_table, synthetic_models, table_rows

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


@pytest.mark.skipif(not HAVE_BPY, reason="bpy (pip install 'vidihand[blender]', ~370 MB) is not installed")
def test_blender_imports_the_glb_as_mano_and_exports_fbx(tmp_path):
    import bpy

    models = synthetic_models(tmp_path / "mano")
    fps = 24
    table = posed_table(models, 6, seed=7, times=np.arange(6) / fps)
    out = tmp_path / "out"
    assert write_motion_files(table, CAMERA, out, ["glb", "fbx"], models) == ["hands.glb", "hands.fbx"]

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.scene.render.fps = fps
    bpy.ops.import_scene.gltf(filepath=str(out / "hands.glb"))
    vertices = tables.hand_array(table, "vertices")
    frame = 4  # present for both hands in the fixture
    start = bpy.context.scene.frame_start
    bpy.context.scene.frame_set(start + frame if start == 1 else frame)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    for side in ("left", "right"):
        obj = next(o for o in bpy.context.scene.objects if o.type == "MESH" and o.name.startswith(f"{side}_hand"))
        evaluated = obj.evaluated_get(depsgraph)
        mesh = evaluated.to_mesh()
        world = np.array([list(obj.matrix_world @ v.co) for v in mesh.vertices])
        evaluated.to_mesh_clear()
        # Blender is z up: (x, y, z)_blender = (x, −z, y)_glTF, and glTF = (x, −y, −z)_camera
        camera_frame = np.stack([world[:, 0], -world[:, 2], world[:, 1]], axis=1)
        expected = vertices[table_rows(table, side)[frame]]
        assert np.abs(camera_frame - expected).max() < 1e-4, side

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.fbx(filepath=str(out / "hands.fbx"))
    meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]
    assert len(meshes) == 2 and all(len(o.data.vertices) == 778 for o in meshes)
