"""FBX through Blender: Blender (the `bpy` module, `pip install 'vidihand[blender]'`) imports the .glb and exports FBX.

FBX is a closed format with no maintained Python writer; Blender's glTF importer and FBX
exporter are what DCC users would run by hand, so the FBX holds what Blender makes of the .glb:
an armature per hand, the mesh with its 145 shape keys (the morph targets) and the baked action.
"""

from __future__ import annotations

from pathlib import Path

BLENDER_MISSING = (
    "FBX export needs Blender as a Python module (bpy, about 370 MB): pip install 'vidihand[blender]' "
    "(Python 3.11), or leave fbx out of the formats (e.g. infer.formats=[parquet,glb]) and convert the .glb "
    "in Blender: File > Import > glTF 2.0, then File > Export > FBX"
)


def import_bpy():
    """The `bpy` module, or an ImportError that names the extra to install."""
    try:
        import bpy
    except ImportError as exc:
        raise ImportError(BLENDER_MISSING) from exc
    return bpy


def glb_to_fbx(glb: str | Path, fbx: str | Path) -> Path:
    """Import `glb` into an empty Blender scene and export it as `fbx` (animation baked); returns `fbx`."""
    bpy = import_bpy()
    fbx = Path(fbx)
    fbx.parent.mkdir(parents=True, exist_ok=True)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_scene.gltf(filepath=str(glb))
    tmp = fbx.with_name(f".{fbx.stem}.tmp.fbx")
    bpy.ops.export_scene.fbx(filepath=str(tmp), bake_anim=True, add_leaf_bones=False, use_mesh_modifiers=False)
    tmp.replace(fbx)
    return fbx
