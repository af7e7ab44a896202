"""Posing a dataset's MANO fit the way its own layer (smplx, manopth) does: one function per step.

The datasets fit MANO with smplx (ARCTIC, HOT3D) or manopth (HOI4D). Both rotate the shaped hand
about its rest wrist J0(β) and then add `trans`, so a fit's wrist sits at J0(β) + trans, not at
`trans` (docs/conventions.md, "Pose and translation"); PCA poses are expanded with the file's
components; fits in a world frame are carried into the camera frame. The adapters in
`vidihand.sources` read the numbers, these functions turn them into the project's conventions,
and `vidihand.sources.hand_models.DatasetHandModels` holds the per-file constants.
"""

from __future__ import annotations

import numpy as np

from vidihand.hands.geometry import axis_angle_to_matrix

__all__ = ["rest_wrist_basis", "rest_wrist", "pca_to_hand_pose", "world_to_camera", "camera_to_world"]


def rest_wrist_basis(j_regressor: np.ndarray, v_template: np.ndarray, shapedirs: np.ndarray):
    """The rest wrist as a linear function of the shape: J0(β) = j0 + D·β.

    J0 is the wrist row of `J_regressor` applied to the shaped template v_template + shapedirs·β,
    so it is linear in β and two small arrays hold it for every β.

    Args:
        j_regressor: [J, V] joint regressor; row 0 is the wrist.
        v_template: [V, 3] rest template.
        shapedirs: [V, 3, S] shape basis (the one the dataset's layer used).

    Returns:
        j0 [3] and D [3, S].
    """
    row = np.asarray(j_regressor, np.float64)[0]  # [V]
    j0 = row @ np.asarray(v_template, np.float64)
    dirs = np.einsum("v,vcs->cs", row, np.asarray(shapedirs, np.float64))
    return j0, dirs


def rest_wrist(j0: np.ndarray, dirs: np.ndarray, betas: np.ndarray) -> np.ndarray:
    """J0(β) = j0 + D·β, the wrist smplx and manopth rotate the hand about.

    Args:
        j0: [3] and dirs: [3, S], from `rest_wrist_basis`.
        betas: [N, S] shape coefficients.

    Returns:
        [N, 3] rest wrists.
    """
    return j0 + betas @ dirs.T


def pca_to_hand_pose(thetas: np.ndarray, components: np.ndarray, mean: np.ndarray) -> np.ndarray:
    """MANO PCA coefficients → joint rotations relative to the flat hand.

    smplx (use_pca, flat_hand_mean=False) poses the hand with θ·C[:k] + hands_mean; our layer
    takes rotations relative to the flat hand, which is that same sum.

    Args:
        thetas: [N, k] PCA coefficients.
        components: [45, 45] the model's `hands_components` (rows = components).
        mean: [45] the model's `hands_mean`.

    Returns:
        hand_pose [N, 15, 3, 3].
    """
    aa = thetas @ components[: thetas.shape[1]] + mean  # [N, 45]
    return axis_angle_to_matrix(aa.reshape(-1, 15, 3))


def world_to_camera(orient: np.ndarray, wrist: np.ndarray, R: np.ndarray, t: np.ndarray):
    """A world-frame hand (wrist rotation and position) in the camera frame X_cam = R·X_world + t.

    Args:
        orient: [N, 3, 3] wrist rotation, world frame.
        wrist: [N, 3] wrist position, world frame (for a smplx fit J0(β) + transl, `rest_wrist`).
        R: [N, 3, 3] world → camera rotation, per frame.
        t: [N, 3] world → camera translation, per frame.

    Returns:
        Orientation [N, 3, 3] and wrist [N, 3], camera frame.
    """
    return np.einsum("nij,njk->nik", R, orient), np.einsum("nij,nj->ni", R, wrist) + t


def camera_to_world(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The camera's pose in the world: the inverse of the world → camera motion X_cam = R·X_world + t.

    Args:
        R: [N, 3, 3] world → camera rotation, per frame.
        t: [N, 3] world → camera translation, per frame.

    Returns:
        [N, 4, 4] camera → world, X_world = Rᵀ·X_cam − Rᵀ·t.
    """
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    out = np.tile(np.eye(4), (len(R), 1, 1))
    out[:, :3, :3] = np.swapaxes(R, 1, 2)
    out[:, :3, 3] = -np.einsum("nji,nj->ni", R, t)
    return out
