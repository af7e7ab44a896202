"""MANO hand layer (flat-hand, full rotation matrices), a safe MANO pickle reader, and a synthetic
MANO pair for tests and the embedded default.

Conventions (DESIGN.md §3): 21 joints in OpenPose order = the 16 regressed MANO joints plus the
fingertip vertices thumb 745, index 317, middle 444, ring 556, pinky 673, reordered by
`MANO_TO_OPENPOSE`; outputs are root-relative (wrist joint at the origin); `hand_pose` holds the
15 joint rotations relative to the *flat* hand (`hands_mean` is never added).
"""

from __future__ import annotations

import codecs
import copyreg
import io
import logging
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

logger = logging.getLogger(__name__)

NUM_VERTICES = 778
NUM_FACES = 1538
MANO_PARENTS = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)  # 0 wrist, index, middle, pinky, ring, thumb
TIP_VERTEX_IDS = (745, 317, 444, 556, 673)  # thumb, index, middle, ring, pinky (DESIGN.md §3)
MANO_TO_OPENPOSE = (0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20)
MANO_FILES = {"right": "MANO_RIGHT.pkl", "left": "MANO_LEFT.pkl"}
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


# =========================================================================== restricted unpickler


class _ChumpyStandIn:
    """Receives the pickled state of a chumpy object (`Ch`, `Select`, …) without importing chumpy.

    MANO's official pickles store some arrays as chumpy objects; their state holds the numbers
    (`x` for `Ch`; `a`, `idxs`, `preferred_shape` for `reordering.Select`), which is all we need.
    """

    chumpy_class = "chumpy.?"

    def __setstate__(self, state):
        if isinstance(state, tuple):  # (dict, slots) form
            merged = {}
            for part in state:
                merged.update(part or {})
            state = merged
        self.state = state

    def to_array(self) -> np.ndarray:
        st = getattr(self, "state", {})
        if "x" in st:
            return np.asarray(_plain(st["x"]), dtype=np.float64)
        if "a" in st and "idxs" in st:  # chumpy.reordering.Select: a.ravel()[idxs]
            values = np.asarray(_plain(st["a"])).ravel()[np.asarray(_plain(st["idxs"])).ravel()]
            shape = st.get("preferred_shape")
            return values.reshape(tuple(shape)) if shape is not None else values
        if "a" in st and "newshape" in st:  # chumpy.reordering.Reshape
            return np.asarray(_plain(st["a"])).reshape(tuple(st["newshape"]))
        raise pickle.UnpicklingError(
            f"chumpy object {self.chumpy_class} holds no array this reader understands "
            f"(state keys {sorted(st)}); re-save the file with plain numpy arrays (smplx tools/clean_ch.py)"
        )


class _SparseStandIn:
    """Receives a pickled scipy.sparse CSC/CSR matrix (data, indices, indptr, shape) without scipy."""

    sparse_format = "csc"

    def __setstate__(self, state):
        self.state = state

    def to_array(self) -> np.ndarray:
        st = self.state
        shape = tuple(int(n) for n in st.get("_shape", st.get("shape")))
        data = np.asarray(st["data"], dtype=np.float64)
        indices = np.asarray(st["indices"], dtype=np.int64)
        counts = np.diff(np.asarray(st["indptr"], dtype=np.int64))
        # CSC: indptr runs over columns and indices are rows; CSR the other way round.
        outer = np.repeat(np.arange(len(counts)), counts)
        dense = np.zeros(shape, dtype=np.float64)
        if self.sparse_format == "csc":
            np.add.at(dense, (indices, outer), data)
        else:
            np.add.at(dense, (outer, indices), data)
        return dense


def _numpy_globals() -> dict:
    try:  # numpy >= 2
        from numpy._core import multiarray, numeric
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core import multiarray, numeric
    table = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    for prefix in ("numpy.core", "numpy._core"):  # Python-2-era files say numpy.core
        table[(f"{prefix}.multiarray", "_reconstruct")] = multiarray._reconstruct
        table[(f"{prefix}.multiarray", "scalar")] = multiarray.scalar
        table[(f"{prefix}.numeric", "_frombuffer")] = numeric._frombuffer  # protocol-5 re-saves
    return table


def _sparse_class(fmt: str) -> type:
    return type(f"{fmt}_matrix", (_SparseStandIn,), {"sparse_format": fmt})


_SPARSE = {fmt: _sparse_class(fmt) for fmt in ("csc", "csr")}
_ALLOWED = {
    **_numpy_globals(),
    # Python-3-written protocol-2 pickles spell bytes as _codecs.encode(str, 'latin1').
    ("_codecs", "encode"): codecs.encode,
    ("copy_reg", "_reconstructor"): copyreg._reconstructor,
    ("copyreg", "_reconstructor"): copyreg._reconstructor,
    ("__builtin__", "object"): object,
    ("builtins", "object"): object,
    ("__builtin__", "set"): set,
    ("builtins", "set"): set,
    ("__builtin__", "frozenset"): frozenset,
    ("builtins", "frozenset"): frozenset,
}
for _fmt, _cls in _SPARSE.items():
    for _module in (f"scipy.sparse.{_fmt}", f"scipy.sparse._{_fmt}", "scipy.sparse"):
        _ALLOWED[(_module, f"{_fmt}_matrix")] = _cls
_CHUMPY_CLASSES: dict[str, type] = {}


class RefusedGlobalError(pickle.UnpicklingError):
    """The pickle asked for a class or function outside the MANO allow-list."""


class _RestrictedUnpickler(pickle.Unpickler):
    """Admits only the numpy / scipy-sparse / chumpy classes MANO files contain; refuses the rest.

    A pickle can call any importable callable; refusing everything else at `find_class` means a
    tampered file cannot run code — it fails with an error naming what it asked for.
    """

    def find_class(self, module: str, name: str):
        if (module, name) in _ALLOWED:
            return _ALLOWED[(module, name)]
        if module == "chumpy" or module.startswith("chumpy."):
            key = f"{module}.{name}"
            if key not in _CHUMPY_CLASSES:
                _CHUMPY_CLASSES[key] = type(name, (_ChumpyStandIn,), {"chumpy_class": key})
            return _CHUMPY_CLASSES[key]
        raise RefusedGlobalError(
            f"refusing to load global {module}.{name}: a MANO file only contains numpy, scipy.sparse "
            "and chumpy objects, so this file is not one (or has been tampered with)"
        )


def _plain(value):
    """Replace stand-ins by numpy arrays, recursively."""
    if isinstance(value, (_ChumpyStandIn, _SparseStandIn)):
        return value.to_array()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_plain(v) for v in value)
    return value


def load_mano_pickle(path: str | Path) -> dict:
    """Read a MANO pickle (Python 2 or 3) with the restricted unpickler; values become numpy arrays."""
    path = Path(path)
    if not path.is_file():
        raise HandModelError(
            f"{path}: MANO file not found; point hand_model.path at the folder holding MANO_RIGHT.pkl and MANO_LEFT.pkl"
        )
    raw = path.read_bytes()
    try:
        data = _RestrictedUnpickler(io.BytesIO(raw), encoding="latin1").load()
    except RefusedGlobalError as exc:
        raise HandModelError(f"{path}: {exc}") from exc
    except Exception as exc:  # truncated or not a pickle at all
        raise HandModelError(f"{path}: not a readable MANO pickle ({type(exc).__name__}: {exc})") from exc
    if not isinstance(data, dict):
        raise HandModelError(f"{path}: expected a dict of MANO arrays, found {type(data).__name__}")
    try:
        data = _plain(data)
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
    """betas [B, S], shapedirs [V, 3, S] → per-vertex offsets [B, V, 3]."""
    return torch.einsum("bs,vcs->bvc", betas, shapedirs)  # offset[b,v,c] = Σ_s β[b,s]·D[v,c,s]


def vertices_to_joints(j_regressor: torch.Tensor, vertices: torch.Tensor) -> torch.Tensor:
    """j_regressor [J, V], vertices [B, V, 3] → joints [B, J, 3]."""
    return torch.einsum("jv,bvc->bjc", j_regressor, vertices)


def pose_feature(rotations: torch.Tensor) -> torch.Tensor:
    """rotations [B, 16, 3, 3] → the pose-blend-shape input [B, 135] = vec(R_j − I), j = 1…15."""
    eye = torch.eye(3, dtype=rotations.dtype, device=rotations.device)
    return (rotations[:, 1:] - eye).reshape(rotations.shape[0], -1)


def rigid_transforms(rotations: torch.Tensor, joints: torch.Tensor, parents) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward kinematics.

    rotations [B, J, 3, 3] (local, joint 0 = global), joints [B, J, 3] rest positions.
    Returns posed joints [B, J, 3] and A [B, J, 4, 4], the transforms that carry a *rest-pose*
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
    """Linear blend skinning. vertices [B, V, 3] rest (shaped + posed), weights [V, J], A [B, J, 4, 4]."""
    T = torch.einsum("vj,bjrc->bvrc", weights, A)  # T[b,v] = Σ_j w[v,j]·A[b,j]
    return (T[..., :3, :3] @ vertices[..., None])[..., 0] + T[..., :3, 3]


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
        """Load from a folder with MANO_RIGHT.pkl / MANO_LEFT.pkl, or from one such file."""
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
        """global_orient [B, 3, 3], hand_pose [B, 15, 3, 3] (flat-hand relative), betas [B, 10]."""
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
    return {side: HandModel.from_mano(path, side) for side in ("left", "right")}


# =========================================================================== synthetic MANO pair


def write_synthetic_mano(folder: str | Path, seed: int = 0) -> Path:
    """Write a synthetic MANO_RIGHT.pkl / MANO_LEFT.pkl pair into `folder` (vidihand/synthetic_mano.py)."""
    from .synthetic_mano import write_synthetic_mano as write

    return write(folder, seed)


def mirror_model(right: dict) -> dict:
    """The left-hand model dict mirroring a right-hand one (vidihand/synthetic_mano.py)."""
    from .synthetic_mano import mirror_model as mirror

    return mirror(right)
