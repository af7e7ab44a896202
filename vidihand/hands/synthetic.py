"""A synthetic but structurally faithful MANO pair, for tests and the embedded default.

Same keys, shapes and kinematic tree as the official MANO files, 778 vertices and 1538 faces,
fingertips at the standard vertex ids, a sparse J_regressor, pickled with the class paths of the
official Python-2-era files so that it exercises the same restricted loader
(`vidihand.hands.mano.load_mano_pickle`). Left = mirror of right.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from vidihand.conventions import MANO_FILES, MANO_PARENTS, NUM_FACES, NUM_VERTICES, TIP_VERTEX_IDS

# =========================================================================== synthetic MANO pair
#
# A right hand built from tubes: a palm tube (wrist ring of 12, then rings of 34) whose knuckle
# ring splits into four finger tubes (rings of 10, neighbours sharing a side vertex, a small web
# triangle between them) closed by a fan at a fingertip vertex, plus a closed thumb tube. The
# counts are chosen so that V = 778 and F = 1538 exactly, as MANO; the wrist stays open like MANO.
# Axes of the template: fingers along +x, back of the hand +y, thumb towards −z.

_RING = 10  # vertices per finger ring
_FINGER_RING_S = (0.12, 0.24, 0.36, 0.45, 0.55, 0.64, 0.72, 0.81, 0.89, 0.95)
_THUMB_RING_S = (0.0, 0.1, 0.2, 0.3, 0.43, 0.52, 0.62, 0.73, 0.81, 0.88, 0.93, 0.97)
_PALM_Q = (0.15, 0.3, 0.45, 0.6, 0.75, 0.88, 1.0)
# index, middle, ring, pinky: MANO joints (MCP, PIP, DIP), length MCP→tip (m), knuckle x (m)
_FINGERS = (
    ((1, 2, 3), 0.076, 0.090),
    ((4, 5, 6), 0.083, 0.094),
    ((10, 11, 12), 0.078, 0.090),
    ((7, 8, 9), 0.063, 0.082),
)
_FINGER_JOINT_S = (0.0, 0.45, 0.72)
_THUMB_JOINT_S = (0.0, 0.43, 0.73)


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _chain_weights(s: float, chain, boundaries, band: float = 0.1) -> np.ndarray:
    """Skinning weights [16] of a point at fraction s along a digit: wrist → chain[0] → … blended
    over ±band/2 around each joint, so the skin bends smoothly instead of tearing."""
    a = [_smoothstep((s - b) / band + 0.5) for b in boundaries]
    w = np.zeros(16)
    w[0] = 1 - a[0]
    for k, joint in enumerate(chain):
        w[joint] = a[k] - (a[k + 1] if k + 1 < len(a) else 0.0)
    return w


def _ring(center, d, e_y, radius_y, radius_z, n=_RING):
    """n points around `center` in the plane ⟂ d; angle 0 at −e_z, π/2 at +e_y (dorsal)."""
    e_z = np.cross(d, e_y)
    alpha = 2 * np.pi * np.arange(n) / n
    return center + np.sin(alpha)[:, None] * radius_y * e_y - np.cos(alpha)[:, None] * radius_z * e_z


def _tube_faces(a, b):
    """Quads between two rings of equal size (b further along the axis), outward-facing."""
    n = len(a)
    out = []
    for j in range(n):
        k = (j + 1) % n
        out += [(a[j], a[k], b[j]), (a[k], b[k], b[j])]
    return out


def _zip_faces(a, b):
    """Triangles between rings of different sizes that start at the same angle (b further along)."""
    out, i, j = [], 0, 0
    na, nb = len(a), len(b)
    while i < na or j < nb:
        # Advance on the ring whose next vertex comes first in angle.
        if j >= nb or (i < na and (i + 1) / na <= (j + 1) / nb):
            out.append((a[i % na], a[(i + 1) % na], b[j % nb]))
            i += 1
        else:
            out.append((a[i % na], b[(j + 1) % nb], b[j % nb]))
            j += 1
    return out


def build_synthetic_right_hand(rng: np.random.Generator) -> dict:
    """The synthetic right hand's mesh, skinning and joint regressor.

    Args:
        rng: draws the small random variations (finger lengths, radius) of this hand.

    Returns:
        {"v_template": [778, 3], "faces": [1538, 3], "weights": [778, 16], "j_regressor":
        [16, 778], "finger_axis": [778, 3] (unit digit direction per vertex, for the shape blend
        shapes)}, in the final vertex order with the tips at TIP_VERTEX_IDS.
    """
    verts, weights, axis, faces = [], [], [], []
    regress = {}  # joint → vertex ids averaged

    def add(points, w_list, d):
        start = len(verts)
        verts.extend(points)
        weights.extend(w_list)
        axis.extend([d] * len(points))
        return list(range(start, len(verts)))

    x_dir, y_dir = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    r = 0.0095 * (1 + 0.03 * rng.standard_normal())
    centers_z = np.array([-3, -1, 1, 3]) * r
    lengths = [L * (1 + 0.03 * rng.standard_normal()) for _, L, _ in _FINGERS]
    knuckle_x = [xk for _, _, xk in _FINGERS]
    # Knuckle ring: per finger the 10-ring, sides shared by neighbours.
    base = [_ring(np.array([knuckle_x[f], 0, centers_z[f]]), x_dir, y_dir, r, r) for f in range(4)]
    # Palm ring columns, in ring order: S0, dorsal of fingers 0-3, S4, palmar of fingers 3-0.
    cols = (
        [(0, 0)]
        + [(f, i) for f in range(4) for i in (1, 2, 3, 4)]
        + [(3, 5)]
        + [(f, i) for f in (3, 2, 1, 0) for i in (6, 7, 8, 9)]
    )
    wrist_ids = add(_ring(np.zeros(3), x_dir, y_dir, 0.013, 0.028, n=12), [np.eye(16)[0]] * 12, x_dir)
    regress[0] = wrist_ids
    prev = wrist_ids
    for qi, q in enumerate(_PALM_Q):
        pts, ws = [], []
        for f, i in cols:
            p = base[f][i].copy()
            p[0] *= q
            p[1] *= 1.3 - 0.3 * q * q  # the palm is thicker than the knuckles
            p[2] *= 0.78 + 0.22 * q  # and narrows towards the wrist
            pts.append(p)
            chain = _FINGERS[f][0]
            ws.append(_chain_weights((p[0] - knuckle_x[f]) / lengths[f], chain, _FINGER_JOINT_S))
        ids = add(pts, ws, x_dir)
        faces += _zip_faces(prev, ids) if qi == 0 else _tube_faces(prev, ids)
        prev = ids
    knuckle = dict(zip(cols, prev))
    for k in (1, 2, 3):  # shared side vertex between fingers k−1 and k, and the web triangles
        w = np.zeros(16)
        w[0], w[_FINGERS[k - 1][0][0]], w[_FINGERS[k][0][0]] = 0.5, 0.25, 0.25
        (sk,) = add([base[k][0]], [w], x_dir)
        knuckle[(k - 1, 5)] = knuckle[(k, 0)] = sk
        faces += [(knuckle[(k - 1, 4)], knuckle[(k, 1)], sk), (knuckle[(k - 1, 6)], sk, knuckle[(k, 9)])]
    tips = []
    for f, (chain, _, _) in enumerate(_FINGERS):
        ring_ids = [knuckle[(f, i)] for i in range(_RING)]
        regress[chain[0]] = ring_ids
        c0 = np.array([knuckle_x[f], 0, centers_z[f]])
        for s in _FINGER_RING_S:
            rad = r * (1 - 0.18 * s) * np.sqrt(max(0.0, 1 - (max(0.0, s - 0.85) / 0.15) ** 2))
            ids = add(
                _ring(c0 + s * lengths[f] * x_dir, x_dir, y_dir, rad, rad),
                [_chain_weights(s, chain, _FINGER_JOINT_S)] * _RING,
                x_dir,
            )
            faces += _tube_faces(ring_ids, ids)
            ring_ids = ids
            for joint, sj in zip(chain[1:], _FINGER_JOINT_S[1:]):
                if s == sj:
                    regress[joint] = ids
        (tip,) = add([c0 + lengths[f] * x_dir], [_chain_weights(1.0, chain, _FINGER_JOINT_S)], x_dir)
        faces += [(ring_ids[j], ring_ids[(j + 1) % _RING], tip) for j in range(_RING)]
        tips.append(tip)
    # Thumb: a closed tube from inside the thenar region, pointing forward, down and outward.
    t_dir = np.array([0.62, -0.25, -0.74])
    t_dir /= np.linalg.norm(t_dir)
    t_y = y_dir - (y_dir @ t_dir) * t_dir
    t_y /= np.linalg.norm(t_y)
    t_base, t_len, t_r = np.array([0.026, -0.006, -0.024]), 0.100 * (1 + 0.03 * rng.standard_normal()), 0.0115
    thumb_chain = (13, 14, 15)
    ring_ids = None
    for s in _THUMB_RING_S:
        rad = t_r * (1.15 - 0.3 * s) * np.sqrt(max(0.0, 1 - (max(0.0, s - 0.85) / 0.15) ** 2))
        ids = add(
            _ring(t_base + s * t_len * t_dir, t_dir, t_y, rad, rad),
            [_chain_weights(s, thumb_chain, _THUMB_JOINT_S)] * _RING,
            t_dir,
        )
        if ring_ids is None:  # flat cap facing back into the palm
            faces += [(ids[0], ids[j + 1], ids[j]) for j in range(1, _RING - 1)]
        else:
            faces += _tube_faces(ring_ids, ids)
        for joint, sj in zip(thumb_chain, _THUMB_JOINT_S):
            if s == sj:
                regress[joint] = ids
        ring_ids = ids
    (thumb_tip,) = add([t_base + t_len * t_dir], [_chain_weights(1.0, thumb_chain, _THUMB_JOINT_S)], t_dir)
    faces += [(ring_ids[j], ring_ids[(j + 1) % _RING], thumb_tip) for j in range(_RING)]
    tips = [thumb_tip] + tips  # thumb, index, middle, ring, pinky
    assert len(verts) == NUM_VERTICES and len(faces) == NUM_FACES, (len(verts), len(faces))

    # Move the five tips to MANO's fingertip vertex ids; everything else keeps its order.
    order = [i for i in range(NUM_VERTICES) if i not in tips]
    new_of_old = np.empty(NUM_VERTICES, dtype=np.int64)
    free = iter(sorted(set(range(NUM_VERTICES)) - set(TIP_VERTEX_IDS)))
    for old in order:
        new_of_old[old] = next(free)
    new_of_old[tips] = TIP_VERTEX_IDS
    perm = np.argsort(new_of_old)  # perm[new] = old
    j_regressor = np.zeros((16, NUM_VERTICES))
    for joint, ids in regress.items():
        j_regressor[joint, new_of_old[ids]] = 1.0 / len(ids)
    return {
        "v_template": np.asarray(verts)[perm],
        "faces": new_of_old[np.asarray(faces)],
        "weights": np.asarray(weights)[perm],
        "j_regressor": j_regressor,
        "finger_axis": np.asarray(axis)[perm],
    }


def _synthetic_right_model(seed: int) -> dict:
    """The right model's content under the official MANO keys (all plain numpy)."""
    rng = np.random.default_rng(seed)
    hand = build_synthetic_right_hand(rng)
    v, axis, weights = hand["v_template"], hand["finger_axis"], hand["weights"]
    j_regressor = hand["j_regressor"]
    joints = j_regressor @ v
    # Shape space: 0 overall size, 1 digit length, 2 palm width, 3 thickness, 4-9 smooth random fields.
    digit_base = np.where(axis[:, :1] > 0.99, np.array([[0.088, 0, 0]]), joints[13])
    along = np.clip(((v - digit_base) * axis).sum(1, keepdims=True), 0, None)
    shapedirs = np.zeros((NUM_VERTICES, 3, 10))
    shapedirs[:, :, 0] = 0.05 * (v - joints[0])
    shapedirs[:, :, 1] = 0.08 * along * axis
    shapedirs[:, 2, 2] = 0.08 * v[:, 2]
    shapedirs[:, 1, 3] = 0.10 * v[:, 1]
    for k in range(4, 10):
        A = rng.normal(scale=0.02, size=(3, 3))
        wave = rng.normal(scale=60.0, size=(3, 3))
        phase = rng.uniform(0, 2 * np.pi, size=3)
        shapedirs[:, :, k] = (v - v.mean(0)) @ A.T + 0.0015 * np.sin(v @ wave.T + phase)
    # Pose correctives: small, and only on vertices the joint actually moves.
    posedirs = rng.normal(scale=0.0015, size=(NUM_VERTICES, 3, 15, 9)) * weights[:, None, 1:, None]
    components, _ = np.linalg.qr(rng.normal(size=(45, 45)))
    return {
        "v_template": v,
        "shapedirs": shapedirs,
        "posedirs": posedirs.reshape(NUM_VERTICES, 3, 135),
        "J_regressor": j_regressor,
        "kintree_table": np.array([[2**32 - 1] + list(MANO_PARENTS[1:]), list(range(16))], dtype=np.int64),
        "weights": weights,
        "f": hand["faces"].astype(np.uint32),
        "J": joints,
        "hands_components": components.T,
        "hands_mean": rng.normal(scale=0.15, size=45),
        "hands_coeffs": rng.normal(scale=0.5, size=(1554, 45)),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


def mirror_model(right: dict) -> dict:
    """The x-mirrored (left) counterpart of a right model dict: left(M R M, M θ M, β) = M·right(R, θ, β)."""
    m = np.array([-1.0, 1.0, 1.0])
    aa_mirror = np.tile(np.array([1.0, -1.0, -1.0]), 15)  # axis-angle of M R M is (a_x, −a_y, −a_z)
    pd = right["posedirs"].reshape(NUM_VERTICES, 3, 15, 3, 3)
    pd = pd * m[None, :, None, None, None] * m[None, None, None, :, None] * m[None, None, None, None, :]
    left = dict(right)
    left.update(
        v_template=right["v_template"] * m,
        shapedirs=right["shapedirs"] * m[None, :, None],
        posedirs=pd.reshape(NUM_VERTICES, 3, 135),
        J=right["J"] * m,
        f=right["f"][:, [0, 2, 1]],  # a mirror flips orientation; keep normals outward
        hands_components=right["hands_components"] * aa_mirror,
        hands_mean=right["hands_mean"] * aa_mirror,
    )
    return left


class _LegacyCscMatrix:
    """Pickled with scipy's legacy class path (see `_legacy_pickle`), state as scipy stores it."""

    def __init__(self, dense: np.ndarray):
        rows, cols = np.nonzero(dense.T)  # column-major order: CSC
        self.__dict__.update(
            _shape=dense.shape,
            maxprint=50,
            format="csc",
            data=dense.T[rows, cols].astype(np.float64),
            indices=cols.astype(np.int32),
            indptr=np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=dense.shape[1]))]).astype(np.int32),
        )


def _legacy_pickle(model: dict) -> bytes:
    """Protocol 2 with the class paths of the official (Python 2 era) files: numpy.core.multiarray
    and scipy.sparse.csc.csc_matrix, so the synthetic files exercise the same restricted loader."""
    payload = dict(model, J_regressor=_LegacyCscMatrix(model["J_regressor"]))
    raw = pickle.dumps(payload, protocol=2)
    raw = raw.replace(f"c{__name__}\n_LegacyCscMatrix\n".encode(), b"cscipy.sparse.csc\ncsc_matrix\n")
    return raw.replace(b"cnumpy._core.multiarray\n", b"cnumpy.core.multiarray\n")


def write_synthetic_mano(folder: str | Path, seed: int = 0) -> Path:
    """Write MANO_RIGHT.pkl and MANO_LEFT.pkl (left = mirror of right) into `folder`; return it."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    right = _synthetic_right_model(seed)
    for side, model in (("right", right), ("left", mirror_model(right))):
        tmp = folder / f".{MANO_FILES[side]}.tmp"
        tmp.write_bytes(_legacy_pickle(model))
        tmp.replace(folder / MANO_FILES[side])
    return folder
