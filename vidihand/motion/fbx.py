"""FBX through Blender: Blender (the `bpy` module, `pip install 'vidihand[blender]'`) imports the .glb and exports FBX.

FBX is a closed format with no maintained Python writer; Blender's glTF importer and FBX
exporter are what DCC users would run by hand, so the FBX holds what Blender makes of the .glb:
one armature holding both hands' bones, the meshes with their 145 shape keys (the morph targets)
and the baked action.

Three things of Blender 5.0's glTF importer are put right after the import (`import_glb`), or the
imported hands are not MANO or not where the video saw them:

- A shape key's value is clamped to its slider range, [0, 1] by default. The importer widens
  that range to take in the first keyframe's weight only, so every later β or pose-corrective
  weight outside [0, 1] was cut (measured: 0.7 to 1.7 cm off at the synthetic pair's frames
  after the first). We widen each range to the weights the key's own animation curve holds.
- Keyframe times become frames t · fps · fps_base, while Blender plays fps / fps_base frames a
  second. For an integer rate (fps_base 1) they agree; for 29.97 (30 / 1.001) they do not. We
  import with fps_base = rate / fps, so frame k of the video lands on Blender frame k, then set
  fps_base = fps / rate, so Blender (and the FBX) plays at the video's rate.
- The camera keeps the vertical field of view only (glTF has no principal point, and the
  importer leaves the aspect ratio to the render size): we set the video's size, pixel aspect
  and principal point from the intrinsics in the camera's extras (`match_video_camera`).

Keyframe times are float32 in glTF, so at a constant rate a key lands a hair off its whole
frame (0.002 frames 10 minutes in, 0.015 after two hours), and a STEP key (a hand appearing)
then shows one frame late: keys within `SNAP_FRAMES` of a whole frame are moved onto it. The
scene's frame range is the video's, since the FBX exporter bakes the animation at every frame of
that range (the factory range, 1…250, would drop frame 0 and run on past the video's end).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

BLENDER_MISSING = (
    "FBX export needs Blender as a Python module (bpy, about 370 MB): pip install 'vidihand[blender]' "
    "(Python 3.11), or leave fbx out of the formats (e.g. infer.formats=[parquet,glb]) and convert the .glb "
    "in Blender: File > Import > glTF 2.0, then File > Export > FBX"
)
# Blender's limits on a shape key's slider range
SLIDER_LIMIT = 10.0
# a keyframe this close to a whole frame is put on it (a variable frame rate's keys stay where they are)
SNAP_FRAMES = 0.05
# the frame rate assumed for a glb of one frame (any works: there is one keyframe)
SINGLE_FRAME_RATE = 30.0


def import_bpy():
    """The `bpy` module, or an ImportError that names the extra to install."""
    try:
        import bpy
    except ImportError as exc:
        raise ImportError(BLENDER_MISSING) from exc
    return bpy


def read_glb_video(glb: str | Path) -> tuple[np.ndarray, float, dict | None]:
    """The glb's keyframe times [T] (seconds, its animation's), the video's frame rate and its camera.

    The rate is the one `write_glb` keeps in the file's extras (float64); a glb without it gets
    one over the median interval of its (float32) times. The camera is the intrinsics
    {fx, fy, cx, cy, width, height} of the camera's extras, or None.
    """
    import pygltflib as gl

    doc = gl.GLTF2().load(str(glb))
    if not doc.animations or not doc.animations[0].samplers:
        raise ValueError(f"{glb}: no animation; write it with vidihand.motion.write_motion_files")
    acc = doc.accessors[doc.animations[0].samplers[0].input]
    view = doc.bufferViews[acc.bufferView]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    times = np.frombuffer(doc.binary_blob(), dtype=np.float32, count=acc.count, offset=start).astype(np.float64)
    rate = ((doc.extras or {}).get("vidihand") or {}).get("frame_rate")
    if not rate:
        steps = np.diff(times)
        rate = 1.0 / np.median(steps) if len(steps) and np.median(steps) > 0 else SINGLE_FRAME_RATE
    extras = doc.cameras[0].extras if doc.cameras else None
    keys = ("fx", "fy", "cx", "cy", "width", "height")
    camera = {k: float(extras[k]) for k in keys} if extras and all(k in extras for k in keys) else None
    return times, float(rate), camera


def import_glb(glb: str | Path):
    """Import `glb` into an empty Blender scene, as MANO and seen as the video saw it; returns `bpy`.

    The scene plays at the video's frame rate, frame k of the video is Blender frame
    round(t_k · rate) (frame 0 at time 0), the frame range is the video's, and the scene camera
    is `video_camera` with the video's size, focal lengths and principal point
    (`match_video_camera`), so that a render is the overlay's view.
    """
    bpy = import_bpy()
    times, rate, camera = read_glb_video(glb)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    whole = max(1, round(rate))
    scene.render.fps, scene.render.fps_base = whole, rate / whole  # the importer's t · fps · fps_base = t · rate
    bpy.ops.import_scene.gltf(filepath=str(glb), disable_bone_shape=True)
    scene.render.fps_base = whole / rate  # Blender's rate fps / fps_base = rate
    scene.frame_start, scene.frame_end = round(times[0] * rate), round(times[-1] * rate)
    _snap_keys_to_frames(bpy)
    _widen_shape_key_ranges(bpy)
    cameras = [o for o in scene.objects if o.type == "CAMERA"]
    if camera is not None and cameras:
        match_video_camera(scene, cameras[0], camera)
    return bpy


def match_video_camera(scene, obj, camera: dict) -> None:
    """Make `obj` (the imported `video_camera`) the scene's camera with the video's pinhole.

    glTF's camera has a vertical field of view and nothing else, which Blender imports as
    angle_y; the rest comes from the intrinsics in its extras. The render size is the video's;
    fx ≠ fy is a pixel aspect (pixel width : height = fy : fx, Blender keeping both ≥ 1); the
    principal point is the lens shift, which with the vertical sensor fit is in units of the
    frame's height (pixel-aspect corrected, Blender's camera view plane), positive x to the
    right and y up, against the image's y down.
    """
    fx, fy, cx, cy, width, height = (camera[k] for k in ("fx", "fy", "cx", "cy", "width", "height"))
    scene.camera = obj
    render = scene.render
    render.resolution_x, render.resolution_y, render.resolution_percentage = int(width), int(height), 100
    render.pixel_aspect_x, render.pixel_aspect_y = max(fy / fx, 1.0), max(fx / fy, 1.0)
    span = height * render.pixel_aspect_y / render.pixel_aspect_x  # the frame's height in x pixels
    obj.data.sensor_fit = "VERTICAL"
    obj.data.angle_y = 2 * np.arctan(height / (2 * fy))
    obj.data.shift_x = (width / 2 - cx) / span
    obj.data.shift_y = (cy - height / 2) / height


def _snap_keys_to_frames(bpy) -> None:
    """Put every keyframe within `SNAP_FRAMES` of a whole frame on that frame (its handles move with it)."""
    for action in bpy.data.actions:
        for layer in action.layers:
            for strip in layer.strips:
                for bag in strip.channelbags:
                    for curve in bag.fcurves:
                        for point in curve.keyframe_points:
                            shift = round(point.co[0]) - point.co[0]
                            if 0 < abs(shift) < SNAP_FRAMES:
                                for co in (point.co, point.handle_left, point.handle_right):
                                    co[0] += shift
                        curve.update()


def _widen_shape_key_ranges(bpy) -> None:
    """Let every animated shape key reach the weights its curve holds (Blender clamps to the slider range)."""
    from bpy_extras import anim_utils

    for key in bpy.data.shape_keys:
        anim = key.animation_data
        bag = anim_utils.action_get_channelbag_for_slot(anim.action, anim.action_slot) if anim else None
        for curve in bag.fcurves if bag else []:
            if not curve.data_path.startswith("key_blocks["):
                continue
            block = key.path_resolve(curve.data_path.rsplit(".", 1)[0])
            values = [p.co[1] for p in curve.keyframe_points]
            block.slider_min = max(-SLIDER_LIMIT, min(block.slider_min, *values))
            block.slider_max = min(SLIDER_LIMIT, max(block.slider_max, *values))


def glb_to_fbx(glb: str | Path, fbx: str | Path) -> Path:
    """Import `glb` into an empty Blender scene and export it as `fbx` (animation baked); returns `fbx`."""
    fbx = Path(fbx)
    fbx.parent.mkdir(parents=True, exist_ok=True)
    bpy = import_glb(glb)
    tmp = fbx.with_name(f".{fbx.stem}.tmp.fbx")
    # every frame kept: the exporter's default simplification drops keys it deems redundant (measured 0.06 mm off)
    bpy.ops.export_scene.fbx(
        filepath=str(tmp), bake_anim=True, bake_anim_simplify_factor=0.0, add_leaf_bones=False, use_mesh_modifiers=False
    )
    tmp.replace(fbx)
    return fbx
