"""One video's hands written in each asked format, under the file names users find them by."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pyarrow as pa

from vidihand.hands.mano import HandModel
from vidihand.motion.bvh import write_bvh
from vidihand.motion.gltf import write_glb
from vidihand.motion.npz import write_npz
from vidihand.motion.tracks import hand_tracks

# What `infer.formats` may name; parquet (hands.parquet) is the table itself, always written by its caller.
FORMATS = ("parquet", "glb", "bvh", "npz", "fbx")
GLB_FILE = "hands.glb"
NPZ_FILE = "hands.npz"
FBX_FILE = "hands.fbx"


def bvh_file(side: str) -> str:
    return f"hands_{side}.bvh"


def world_name(name: str) -> str:
    """The world-frame variant's file name: hands.glb → hands_world.glb, hands_left.bvh → hands_world_left.bvh."""
    return name.replace("hands", "hands_world", 1)


def format_problem(formats) -> str | None:
    """Why `formats` cannot be written (unknown names), or None."""
    unknown = [f for f in formats if f not in FORMATS]
    if unknown:
        return f"formats {unknown} unknown; allowed: {list(FORMATS)} (e.g. infer.formats=[parquet,glb,bvh,npz])"
    return None


def write_motion_files(
    table: pa.Table,
    camera: dict,
    out_dir: str | Path,
    formats,
    hand_models: dict[str, HandModel],
    score_threshold: float = 0.5,
    fps: float | None = None,
    trajectory=None,
    offset_s: float = 0.0,
    max_gap_s: float | None = None,
) -> list[str]:
    """Write the hands of one video in `formats` (besides parquet, which is the table) into `out_dir`.

    Args:
        table: the video's `hands` table (infer's hands.parquet: `time_s` gives the frame times).
        camera: {fx, fy, cx, cy, width, height} of the video, pixels.
        out_dir: folder to write into.
        formats: names from `FORMATS`; "parquet" is skipped here.
        hand_models: {side: HandModel} the table was predicted with.
        score_threshold: a hand scoring at or below it is absent in that frame.
        fps: frame rate, only for a table without `time_s`.
        trajectory: the camera's poses (`world.read_tum`, `world.read_aria_trajectory`): the glb,
            bvh and npz are also written in its world frame (`hands_world*`), the camera node
            moving with the poses; frames without a pose are absent there.
        offset_s, max_gap_s: how frames meet the trajectory (`world.poses_at`).

    Returns:
        The names of the files written, in `out_dir`.

    Raises:
        ValueError: an unknown format.
        ImportError: fbx without Blender's bpy (the message names `vidihand[blender]`).
    """
    problem = format_problem(formats)
    if problem:
        raise ValueError(problem)
    wanted = set(formats) - {"parquet"}
    if not wanted:
        return []
    if "fbx" in wanted:
        from vidihand.motion.fbx import import_bpy

        import_bpy()  # before any file is written: a missing extra fails fast, naming it
    out = Path(out_dir)
    tracks = hand_tracks(table, score_threshold, fps)
    written = []
    if "glb" in wanted or "fbx" in wanted:
        glb = out / GLB_FILE if "glb" in wanted else Path(tempfile.mkdtemp()) / GLB_FILE
        write_glb(glb, tracks, hand_models, camera)
        if "glb" in wanted:
            written.append(GLB_FILE)
        if "fbx" in wanted:
            from vidihand.motion.fbx import glb_to_fbx

            glb_to_fbx(glb, out / FBX_FILE)
            written.append(FBX_FILE)
            if "glb" not in wanted:
                glb.unlink()
                glb.parent.rmdir()
    if "bvh" in wanted:
        for side, track in tracks.items():
            write_bvh(out / bvh_file(side), track, hand_models[side])
            written.append(bvh_file(side))
    if "npz" in wanted:
        write_npz(out / NPZ_FILE, tracks, hand_models, camera)
        written.append(NPZ_FILE)
    if trajectory is not None:
        written += _write_world(out, wanted, tracks, hand_models, camera, trajectory, offset_s, max_gap_s)
    return written


def _write_world(out: Path, wanted, tracks, hand_models, camera, trajectory, offset_s, max_gap_s) -> list[str]:
    """The world-frame glb, bvh and npz of the asked formats (FBX stays camera-frame)."""
    from vidihand.motion.world import world_tracks

    world, (R, t, valid) = world_tracks(tracks, trajectory, offset_s, max_gap_s)
    written = []
    if "glb" in wanted:
        write_glb(out / world_name(GLB_FILE), world, hand_models, camera, camera_poses=(R, t))
        written.append(world_name(GLB_FILE))
    if "bvh" in wanted:
        for side, track in world.items():
            write_bvh(out / world_name(bvh_file(side)), track, hand_models[side])
            written.append(world_name(bvh_file(side)))
    if "npz" in wanted:
        write_npz(out / world_name(NPZ_FILE), world, hand_models, camera, camera_poses=(R, t, valid))
        written.append(world_name(NPZ_FILE))
    return written
