"""The hands as MANO parameters in smplx's convention, one .npz per video.

For each side (`left_…`, `right_…`), per frame:

    global_orient [T, 3]   axis-angle of the wrist rotation (camera frame, OpenCV axes)
    hand_pose     [T, 45]  axis-angle of the 15 finger joints, relative to the FLAT hand: load
                           with smplx.MANO(..., use_pca=False, flat_hand_mean=True)
    betas         [T, 10]  shape
    transl        [T, 3]   smplx's `transl` (added after posing about the rest wrist J_0(β)), so
                           that smplx's vertices are ours: wrist − J_0(β), metres
    present       [T]      the hand scores above the threshold in that frame (else its values
                           are held from the nearest frame that has them)
    wrist         [T, 3]   the wrist joint in the camera frame (the project's translation)

and once: `frames` [T] (the video's frame numbers), `times` [T] (seconds), `camera_K`
(fx, fy, cx, cy) and `image_size` (width, height) in the video's pixels, `flat_hand_mean` (True).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vidihand.hands.geometry import matrix_to_axis_angle
from vidihand.hands.mano import HandModel
from vidihand.motion.rotations import nearest_rotation
from vidihand.motion.skeleton import rest_joints
from vidihand.motion.tracks import HandTrack


def smplx_parameters(track: HandTrack, model: HandModel) -> dict[str, np.ndarray]:
    """{global_orient, hand_pose, betas, transl, present, wrist} of one side (module docstring)."""
    T = len(track.frames)
    aa = matrix_to_axis_angle(nearest_rotation(track.rotations))  # [T, 16, 3]
    root = rest_joints(model, track.betas)[:, 0]  # [T, 3] J_0(β): where smplx's root rotates about
    return {
        "global_orient": aa[:, 0],
        "hand_pose": aa[:, 1:].reshape(T, 45),
        "betas": track.betas.copy(),
        "transl": track.wrist - root,
        "present": track.present.copy(),
        "wrist": track.wrist.copy(),
    }


def write_npz(
    path: str | Path,
    tracks: dict[str, HandTrack],
    hand_models: dict[str, HandModel],
    camera: dict,
    camera_poses: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> Path:
    """Write the smplx-convention npz of both hands (module docstring); returns the path.

    With `camera_poses` (R_wc, t_wc, valid per frame: the tracks are then world-frame ones), the
    file also holds them as `camera_R_wc` [T, 3, 3], `camera_t_wc` [T, 3] and `camera_valid` [T].
    """
    path = Path(path)
    first = next(iter(tracks.values()))
    arrays: dict[str, np.ndarray] = {
        "frames": first.frames.astype(np.int64),
        "times": first.times.astype(np.float64),
        "camera_K": np.array([float(camera[k]) for k in ("fx", "fy", "cx", "cy")]),
        "image_size": np.array([int(camera["width"]), int(camera["height"])]),
        "flat_hand_mean": np.array(True),
    }
    if camera_poses is not None:
        arrays.update(camera_R_wc=camera_poses[0], camera_t_wc=camera_poses[1], camera_valid=camera_poses[2])
    for side, track in tracks.items():
        for name, value in smplx_parameters(track, hand_models[side]).items():
            arrays[f"{side}_{name}"] = value if value.dtype == bool else value.astype(np.float32)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)
    return path
