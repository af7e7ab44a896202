"""MANO's skeleton for animation files: joint names, the bind pose and exact per-frame joint transforms.

A DCC tool skins with fixed inverse bind matrices, while MANO's rest joints J(β) = J_reg·(T + S·β)
move with the shape. We bind at a reference shape β̄ (the track's mean) and give every joint, per
frame, the node transform W_j that makes W_j · T(−J̄_j) equal MANO's own skinning transform of
that frame: rotations are MANO's local rotations exactly, and the joints' local translations carry
the per-frame bone lengths. When β is constant over the track, J̄ = J(β) and those translations are
the static bone offsets; only the root's moves.
"""

from __future__ import annotations

import numpy as np
import torch

from vidihand.conventions import MANO_PARENTS
from vidihand.hands.mano import HandModel, rigid_transforms

# MANO order (vidihand.conventions): 0 wrist, then index, middle, pinky, ring, thumb, 3 joints each.
JOINT_NAMES = ("wrist",) + tuple(
    f"{finger}{k}" for finger in ("index", "middle", "pinky", "ring", "thumb") for k in (1, 2, 3)
)
# The fingertip vertex ending each finger chain (BVH End Sites), keyed by the chain's last joint.
TIP_OF_JOINT = {3: 317, 6: 444, 9: 673, 12: 556, 15: 745}

# OpenCV camera frame (x right, y down, z forward) → glTF / BVH world (x right, y up, z backward):
# a half turn about x. The same matrix takes world back to camera (it is its own inverse).
OPENCV_TO_YUP = np.diag([1.0, -1.0, -1.0])


def model_array(model: HandModel, name: str) -> np.ndarray:
    """A buffer of the MANO layer as float64 numpy, wherever the layer lives (the decoder moves it to its device)."""
    value = getattr(model, name).detach().cpu().numpy().astype(np.float64)
    return value.T.reshape(-1, 3, value.shape[0]) if name == "posedirs" else value  # posedirs: back to [V, 3, 135]


def shaped_vertices(model: HandModel, betas: np.ndarray) -> np.ndarray:
    """[..., V, 3] MANO's template plus the shape blend shapes of `betas` [..., 10]."""
    return model_array(model, "v_template") + np.einsum("...s,vcs->...vc", betas, model_array(model, "shapedirs"))


def rest_joints(model: HandModel, betas: np.ndarray) -> np.ndarray:
    """[..., 16, 3] MANO's rest joints J_reg·(T + S·β) of shapes `betas` [..., 10]."""
    return np.einsum("jv,...vc->...jc", model_array(model, "j_regressor"), shaped_vertices(model, betas))


def skin_transforms(model: HandModel, rotations: np.ndarray, betas: np.ndarray, wrist: np.ndarray) -> np.ndarray:
    """[T, 16, 4, 4] per-joint transforms that carry a rest-pose point to its camera-frame position.

    MANO's A_j (`rigid_transforms`) composed with the shift that puts the posed wrist at `wrist`:
    the project's camera-frame vertices are skin(v_rest, A) − J_0(β) + wrist.

    Args:
        rotations: [T, 16, 3, 3] local joint rotations.
        betas: [T, 10] shapes.
        wrist: [T, 3] camera-frame wrist positions, metres.
    """
    joints = torch.from_numpy(rest_joints(model, betas))
    _, A = rigid_transforms(torch.from_numpy(rotations), joints, MANO_PARENTS)
    A = A.numpy().copy()
    A[..., :3, 3] += (wrist - joints[:, 0].numpy())[:, None, :]
    return A


def joint_node_transforms(skin: np.ndarray, bind_joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local (rotation, translation) of each joint node so that world_j · T(−J̄_j) = skin_j exactly.

    Args:
        skin: [T, 16, 4, 4] from `skin_transforms`.
        bind_joints: [16, 3] J̄, the rest joints the inverse bind matrices T(−J̄_j) are built from.

    Returns:
        [T, 16, 3, 3] local rotations and [T, 16, 3] local translations (joint 0's relative to the
        frame the skin is expressed in, the others relative to their parent joint).
    """
    world = skin.copy()
    world[..., :3, 3] += np.einsum("tjrc,jc->tjr", skin[..., :3, :3], bind_joints)  # W_j = skin_j · T(J̄_j)
    local = world.copy()
    parents = np.asarray(MANO_PARENTS[1:])
    local[:, 1:] = np.linalg.inv(world[:, parents]) @ world[:, 1:]
    return local[..., :3, :3], local[..., :3, 3]
