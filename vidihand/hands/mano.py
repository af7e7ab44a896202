"""The MANO hand layer (flat hand, full rotation matrices) and its safe file reader.

Joints: the 21 of `vidihand.conventions` (16 regressed MANO joints plus five fingertip vertices,
OpenPose order). Outputs are root-relative (wrist joint at the origin); `hand_pose` holds the 15
joint rotations relative to the *flat* hand (`hands_mean` is never added).

Linear blend skinning is spelled out one geometric idea per function, as in smplx's `lbs.py`:
shape blend shapes, joint regression, the pose feature, forward kinematics, skinning.
"""

from __future__ import annotations

import logging
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vidihand.conventions import (
    MANO_FILES,
    MANO_PARENTS,
    MANO_TO_OPENPOSE,
    NUM_FACES,
    NUM_VERTICES,
    SIDES,
    TIP_VERTEX_IDS,
)
from vidihand.hands.unpickle import MANO_PICKLES, UnsafePickleError, plain_arrays, restricted_loads

# Named after the stable interface `vidihand.hand_model`, which is where users (and their log
# configurations) know this layer from; the module itself moved.
logger = logging.getLogger("vidihand.hand_model")

REQUIRED_SHAPES = {
    "v_template": (NUM_VERTICES, 3),
    "shapedirs": (NUM_VERTICES, 3, 10),
    "posedirs": (NUM_VERTICES, 3, 135),
    "J_regressor": (16, NUM_VERTICES),
    "weights": (NUM_VERTICES, 16),
    "f": (NUM_FACES, 3),
    "kintree_table": (2, 16),
}


class HandModelError(ValueError):
    """A MANO file that cannot be used: says which file, what is wrong and what to do."""


# =========================================================================== MANO files


def load_mano_pickle(path: str | Path) -> dict:
    """Read a MANO pickle (Python 2 or 3) with the restricted unpickler; values become numpy arrays.

    Args:
        path: one MANO_RIGHT.pkl or MANO_LEFT.pkl (official or synthetic).

    Returns:
        The file's dict, every key of `REQUIRED_SHAPES` checked and turned into a numpy array.

    Raises:
        HandModelError: missing, unreadable, refused (a global outside the allow-list) or misshapen.
    """
    path = Path(path)
    if not path.is_file():
        raise HandModelError(
            f"{path}: MANO file not found; point hand_model.path at the folder holding MANO_RIGHT.pkl and MANO_LEFT.pkl"
        )
    raw = path.read_bytes()
    try:
        data = restricted_loads(raw, MANO_PICKLES)
    except UnsafePickleError as exc:  # a refused global or value, or a bound exceeded
        raise HandModelError(f"{path}: {exc}; this is not a MANO file as published (or it was tampered with)") from None
    except Exception as exc:  # truncated or not a pickle at all
        raise HandModelError(f"{path}: not a readable MANO pickle ({type(exc).__name__}: {exc})") from exc
    if not isinstance(data, dict):
        raise HandModelError(f"{path}: expected a dict of MANO arrays, found {type(data).__name__}")
    try:
        data = plain_arrays(data)
    except pickle.UnpicklingError as exc:  # a chumpy object we cannot turn into an array
        raise HandModelError(f"{path}: {exc}") from exc
    for key, shape in REQUIRED_SHAPES.items():
        if key not in data:
            raise HandModelError(f"{path}: MANO key {key!r} missing (keys present: {sorted(data)})")
        value = np.asarray(data[key])
        if value.shape != shape:
            raise HandModelError(f"{path}: MANO {key!r} has shape {value.shape}, expected {shape}")
        data[key] = value
    return data


def fix_left_shapedirs(left: dict, right: dict, where: str = "MANO_LEFT.pkl") -> bool:
    """Undo the sign bug of the official left model's shape basis, in place; True if it was fixed.

    The left model should be the x-mirror of the right, so its shapedirs x-row should be the
    *negated* right one; the official file carries it un-negated (smplx #48, InterHand2.6M #138).
    HOT3D tests `Σ|L_x − R_x| < 1`; we use the scale-free form of the same test — the left x-row
    is closer to the right's than to its negation — which also works for the synthetic files.

    Args:
        left: the left model's dict (from `load_mano_pickle`); its "shapedirs" may be replaced.
        right: the right model's dict.
        where: what the log line calls the left file.
    """
    lx, rx = left["shapedirs"][:, 0, :], right["shapedirs"][:, 0, :]
    if np.abs(lx - rx).sum() < np.abs(lx + rx).sum():
        left["shapedirs"] = left["shapedirs"].copy()
        left["shapedirs"][:, 0, :] *= -1
        logger.info(
            "%s: left shapedirs x-row matched the right model's; negated it (MANO left-hand shapedirs bug)", where
        )
        return True
    return False


# =========================================================================== LBS, one idea per function


def blend_shapes(betas: torch.Tensor, shapedirs: torch.Tensor) -> torch.Tensor:
    """Per-vertex offsets of the identity blend shapes.

    Args:
        betas: [B, S] shape coefficients.
        shapedirs: [V, 3, S] shape basis.

    Returns:
        [B, V, 3] offsets, Σ_s β[b, s]·D[v, c, s].
    """
    return torch.einsum("bs,vcs->bvc", betas, shapedirs)


def vertices_to_joints(j_regressor: torch.Tensor, vertices: torch.Tensor) -> torch.Tensor:
    """Joints regressed from a mesh.

    Args:
        j_regressor: [J, V] regressor.
        vertices: [B, V, 3] mesh.

    Returns:
        [B, J, 3] joints.
    """
    return torch.einsum("jv,bvc->bjc", j_regressor, vertices)


def pose_feature(rotations: torch.Tensor) -> torch.Tensor:
    """The input of the pose blend shapes, vec(R_j − I) over the 15 non-root joints.

    Args:
        rotations: [B, 16, 3, 3] local joint rotations, joint 0 the global one.

    Returns:
        [B, 135] pose feature.
    """
    eye = torch.eye(3, dtype=rotations.dtype, device=rotations.device)
    return (rotations[:, 1:] - eye).reshape(rotations.shape[0], -1)


def rigid_transforms(rotations: torch.Tensor, joints: torch.Tensor, parents) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward kinematics.

    Args:
        rotations: [B, J, 3, 3] local rotations, joint 0 the global one.
        joints: [B, J, 3] rest-pose joint positions.
        parents: [J] parent of each joint (-1 for the root); parents precede their children.

    Returns:
        Posed joints [B, J, 3] and A [B, J, 4, 4], the transforms that carry a *rest-pose*
        point to its posed position under joint j alone (what skinning blends).
    """
    B, J = joints.shape[:2]
    offsets = joints.clone()
    offsets[:, 1:] = joints[:, 1:] - joints[:, list(parents[1:])]  # each bone relative to its parent
    local = torch.zeros(B, J, 4, 4, dtype=joints.dtype, device=joints.device)
    local[..., :3, :3] = rotations
    local[..., :3, 3] = offsets
    local[..., 3, 3] = 1.0
    chain = [local[:, 0]]
    for j in range(1, J):  # parents precede children in MANO's kinematic table
        chain.append(chain[parents[j]] @ local[:, j])
    world = torch.stack(chain, dim=1)  # [B, J, 4, 4]
    posed_joints = world[..., :3, 3]
    # Remove the rest position: A_j x_rest = R_world (x_rest − J_rest) + J_posed.
    correction = (world[..., :3, :3] @ joints[..., None])[..., 0]
    A = world.clone()
    A[..., :3, 3] = posed_joints - correction
    return posed_joints, A


def skin(vertices: torch.Tensor, weights: torch.Tensor, A: torch.Tensor) -> torch.Tensor:
    """Linear blend skinning.

    Args:
        vertices: [B, V, 3] rest-pose mesh (shaped and pose-corrected).
        weights: [V, J] skinning weights.
        A: [B, J, 4, 4] per-joint transforms of `rigid_transforms`.

    Returns:
        [B, V, 3] posed mesh.
    """
    T = torch.einsum("vj,bjrc->bvrc", weights, A)  # T[b,v] = Σ_j w[v,j]·A[b,j]
    return (T[..., :3, :3] @ vertices[..., None])[..., 0] + T[..., :3, 3]


# =========================================================================== the layer


@dataclass
class HandOutput:
    vertices: torch.Tensor  # [B, 778, 3] root-relative
    joints: torch.Tensor  # [B, 21, 3] root-relative, OpenPose order


class HandModel(nn.Module):
    """Differentiable MANO layer: (global_orient, hand_pose, betas) → root-relative vertices, joints."""

    def __init__(
        self,
        side: str,
        v_template,
        shapedirs,
        posedirs,
        j_regressor,
        weights,
        faces,
        parents=MANO_PARENTS,
        tip_vertex_ids=TIP_VERTEX_IDS,
    ):
        super().__init__()
        if side not in MANO_FILES:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        self.side = side
        self.faces = np.asarray(faces, dtype=np.int64)
        self.parents = tuple(int(p) for p in parents)
        self.tip_vertex_ids = tuple(int(i) for i in tip_vertex_ids)
        f64 = dict(dtype=torch.float64)
        self.register_buffer("v_template", torch.as_tensor(np.asarray(v_template), **f64))
        self.register_buffer("shapedirs", torch.as_tensor(np.asarray(shapedirs), **f64))
        # [V, 3, 135] → [135, V·3] so the pose offsets are one matmul.
        pd = torch.as_tensor(np.asarray(posedirs), **f64)
        self.register_buffer("posedirs", pd.reshape(-1, pd.shape[-1]).T.contiguous())
        self.register_buffer("j_regressor", torch.as_tensor(np.asarray(j_regressor), **f64))
        self.register_buffer("weights", torch.as_tensor(np.asarray(weights), **f64))

    @classmethod
    def from_mano(cls, path: str | Path, side: str) -> HandModel:
        """Load from a folder with MANO_RIGHT.pkl / MANO_LEFT.pkl, or from one such file.

        A left model read from a folder gets the left shapedirs fix (`fix_left_shapedirs`)
        when the right file is beside it.
        """
        if side not in MANO_FILES:
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        path = Path(path)
        file = path / MANO_FILES[side] if path.is_dir() else path
        other_name = MANO_FILES["left" if side == "right" else "right"]
        if file.name == other_name:
            raise HandModelError(
                f"{file}: asked for the {side} hand but the file is {other_name}; pass the folder or {MANO_FILES[side]}"
            )
        data = load_mano_pickle(file)
        if side == "left":
            right_file = file.parent / MANO_FILES["right"]
            if right_file.is_file():
                fix_left_shapedirs(data, load_mano_pickle(right_file), where=str(file))
            else:
                logger.warning(
                    "%s: no %s beside it, so the left shapedirs sign bug cannot be checked", file, MANO_FILES["right"]
                )
        parents = np.asarray(data["kintree_table"])[0].astype(np.int64)
        parents[0] = -1  # the root's stored parent is an arbitrary sentinel (often 2**32 − 1)
        if tuple(parents) != MANO_PARENTS:
            raise HandModelError(f"{file}: kinematic tree {parents.tolist()} is not MANO's {list(MANO_PARENTS)}")
        return cls(
            side,
            data["v_template"],
            data["shapedirs"],
            data["posedirs"],
            data["J_regressor"],
            data["weights"],
            data["f"],
            parents=parents,
        )

    def forward(self, global_orient: torch.Tensor, hand_pose: torch.Tensor, betas: torch.Tensor) -> HandOutput:
        """Pose and shape the hand.

        Args:
            global_orient: [B, 3, 3] wrist rotation.
            hand_pose: [B, 15, 3, 3] joint rotations relative to the flat hand.
            betas: [B, 10] shape coefficients.

        Returns:
            Root-relative vertices [B, 778, 3] and joints [B, 21, 3] (OpenPose order), in the
            dtype and on the device of `global_orient`.
        """
        like = dict(dtype=global_orient.dtype, device=global_orient.device)
        B = global_orient.shape[0]
        rotations = torch.cat([global_orient[:, None], hand_pose], dim=1)  # [B, 16, 3, 3]
        # 1. Shape: template plus identity blend shapes.
        v_shaped = self.v_template.to(**like) + blend_shapes(betas.to(**like), self.shapedirs.to(**like))
        # 2. Rest joints from the shaped mesh.
        rest_joints = vertices_to_joints(self.j_regressor.to(**like), v_shaped)
        # 3. Pose-corrective offsets, linear in vec(R_j − I).
        v_posed = v_shaped + (pose_feature(rotations) @ self.posedirs.to(**like)).reshape(B, -1, 3)
        # 4. Kinematic chain, 5. skinning.
        posed_joints, A = rigid_transforms(rotations, rest_joints, self.parents)
        vertices = skin(v_posed, self.weights.to(**like), A)
        # 6. 21 joints: regressed 16 + fingertip vertices, OpenPose order; then root-relative.
        joints = torch.cat([posed_joints, vertices[:, list(self.tip_vertex_ids)]], dim=1)[:, list(MANO_TO_OPENPOSE)]
        wrist = joints[:, :1]
        return HandOutput(vertices=vertices - wrist, joints=joints - wrist)

    def canonical_joints(self) -> np.ndarray:
        """Flat hand, zero betas, identity orientation: [21, 3] float64, root-relative, OpenPose order."""
        v = self.v_template.detach().cpu().numpy()
        j16 = self.j_regressor.detach().cpu().numpy() @ v
        joints = np.concatenate([j16, v[list(self.tip_vertex_ids)]], 0)[list(MANO_TO_OPENPOSE)]
        return joints - joints[:1]


def load_hand_models(path: str | Path) -> dict[str, HandModel]:
    """{'left': …, 'right': …} from a folder holding the MANO pair."""
    return {side: HandModel.from_mano(path, side) for side in SIDES}
