"""Fixtures of the motion-export tests (tests/test_motion_*.py): a hands table posed by the synthetic MANO pair,
and a glTF evaluator that reads nothing but the file.

The evaluator (pygltflib): node TRS at a keyframe from the animation's samplers, world matrices
down the node tree, skin matrices = world · inverse bind, morphed positions = base + Σ weight ·
target, then linear blend skinning over every JOINTS_n / WEIGHTS_n set.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pygltflib as gl
import pytest
import torch

from cache_schema import tables
from vidihand.conventions import SIDES
from vidihand.hands.geometry import axis_angle_to_matrix
from vidihand.hands.mano import load_hand_models
from vidihand.hands.synthetic import write_synthetic_mano
from vidihand.motion.rotations import quaternion_xyzw_to_matrix

REPO = Path(__file__).resolve().parents[1]
VALIDATE_JS = (
    "const v = require('gltf-validator'); const fs = require('fs');"
    "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1])), {maxIssues: 1000})"
    ".then(r => console.log(JSON.stringify(r))).catch(e => { console.error(String(e)); process.exit(3); });"
)
CAMERA = {"fx": 520.0, "fy": 500.0, "cx": 300.0, "cy": 250.0, "width": 640, "height": 480}
ABSENT = {"left": (3,), "right": (0, 7)}  # frames whose row scores below the threshold
MISSING = {"left": (5,), "right": ()}  # frames with no row at all


def synthetic_models(folder):
    """The synthetic MANO pair written into `folder`, loaded as the project loads it."""
    return load_hand_models(write_synthetic_mano(folder))


def posed_table(models, frames: int = 10, seed: int = 0, constant_betas: bool = False, times=None):
    """A hands table of one video: random poses, shapes and wrists, vertices and joints from the
    project's MANO layer (camera frame = root-relative + wrist), as `infer` writes them; with a
    `time_s` column when `times` is given."""
    rng = np.random.default_rng(seed)
    rows = {k: [] for k in ("segment_id", "frame", "side", "score", "joints3d", "vertices")}
    rows.update(global_orient=[], hand_pose=[], betas=[])
    for side in SIDES:
        go = axis_angle_to_matrix(rng.normal(size=(frames, 3)))
        hp = axis_angle_to_matrix(rng.normal(scale=0.5, size=(frames, 15, 3)))
        betas = rng.normal(size=(1 if constant_betas else frames, 10)).repeat(frames if constant_betas else 1, 0)
        wrist = rng.normal(scale=0.1, size=(frames, 3)) + [0.0, 0.0, 0.6]
        out = models[side](torch.from_numpy(go), torch.from_numpy(hp), torch.from_numpy(betas))
        for t in range(frames):
            if t in MISSING[side]:
                continue
            rows["segment_id"].append("clip")
            rows["frame"].append(t)
            rows["side"].append(side)
            rows["score"].append(0.1 if t in ABSENT[side] else 0.9)
            rows["joints3d"].append(out.joints[t].numpy() + wrist[t])
            rows["vertices"].append(out.vertices[t].numpy() + wrist[t])
            rows["global_orient"].append(go[t])
            rows["hand_pose"].append(hp[t])
            rows["betas"].append(betas[t])
    table = tables.hands_table(**rows)
    if times is not None:
        import pyarrow as pa

        frame = np.asarray(table.column("frame"), dtype=np.int64)
        table = table.append_column("time_s", pa.array(np.asarray(times, dtype=np.float64)[frame]))
    return table


def table_rows(table, side: str) -> dict[int, int]:
    """{frame: row} of one side's rows."""
    sides = table.column("side").to_pylist()
    frames = table.column("frame").to_pylist()
    return {f: i for i, (s, f) in enumerate(zip(sides, frames)) if s == side}


# --------------------------------------------------------------------------- the file's own evaluator


def accessor_array(doc: gl.GLTF2, index: int) -> np.ndarray:
    """Accessor `index` as a numpy array [count, components] (or [count] for SCALAR)."""
    acc = doc.accessors[index]
    view = doc.bufferViews[acc.bufferView]
    dtype = {gl.FLOAT: np.float32, gl.UNSIGNED_SHORT: np.uint16, gl.UNSIGNED_BYTE: np.uint8}[acc.componentType]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc.type]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    data = np.frombuffer(doc.binary_blob(), dtype=dtype, count=acc.count * width, offset=start)
    return data.reshape(acc.count, width) if width > 1 else data


def trs_matrix(node: gl.Node) -> np.ndarray:
    M = np.eye(4)
    R = quaternion_xyzw_to_matrix(np.asarray(node.rotation or [0, 0, 0, 1]))
    S = np.asarray(node.scale or [1, 1, 1], dtype=np.float64)
    M[:3, :3] = R * S[None, :]
    M[:3, 3] = node.translation or [0, 0, 0]
    return M


def pose_at_keyframe(doc: gl.GLTF2, k: int) -> tuple[list[gl.Node], dict[int, np.ndarray]]:
    """Every node's TRS and every mesh node's morph weights at keyframe k (copies; the file is unchanged)."""
    nodes = [gl.Node(rotation=n.rotation, translation=n.translation, scale=n.scale) for n in doc.nodes]
    weights = {}
    (animation,) = doc.animations
    for ch in animation.channels:
        sampler = animation.samplers[ch.sampler]
        out = accessor_array(doc, sampler.output).astype(np.float64)
        node = ch.target.node
        if ch.target.path == "weights":
            n = len(doc.meshes[doc.nodes[node].mesh].weights)
            weights[node] = out.reshape(-1, n)[k]
        else:
            setattr(nodes[node], ch.target.path, list(out[k]))
    return nodes, weights


def world_matrices(doc: gl.GLTF2, nodes: list[gl.Node]) -> dict[int, np.ndarray]:
    parent = {c: i for i, n in enumerate(doc.nodes) for c in (n.children or [])}
    world: dict[int, np.ndarray] = {}

    def of(i):
        if i not in world:
            local = trs_matrix(nodes[i])
            world[i] = of(parent[i]) @ local if i in parent else local
        return world[i]

    for i in range(len(nodes)):
        of(i)
    return world


def evaluate_mesh(doc: gl.GLTF2, node_index: int, k: int) -> np.ndarray:
    """[V, 3] glTF-world positions of the skinned, morphed mesh of node `node_index` at keyframe k."""
    nodes, weights = pose_at_keyframe(doc, k)
    world = world_matrices(doc, nodes)
    node = doc.nodes[node_index]
    skin = doc.skins[node.skin]
    (prim,) = doc.meshes[node.mesh].primitives
    ibm = accessor_array(doc, skin.inverseBindMatrices).astype(np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
    joint_matrices = np.stack([world[j] for j in skin.joints]) @ ibm  # [J, 4, 4]
    position = accessor_array(doc, prim.attributes.POSITION).astype(np.float64)
    for w, target in zip(weights[node_index], prim.targets):
        index = target["POSITION"] if isinstance(target, dict) else target.POSITION  # how pygltflib reads targets
        position = position + w * accessor_array(doc, index).astype(np.float64)
    homogeneous = np.concatenate([position, np.ones((len(position), 1))], axis=1)
    out = np.zeros_like(position)
    s = 0
    while getattr(prim.attributes, f"JOINTS_{s}", None) is not None:
        joints = accessor_array(doc, getattr(prim.attributes, f"JOINTS_{s}")).astype(np.int64)
        wts = accessor_array(doc, getattr(prim.attributes, f"WEIGHTS_{s}")).astype(np.float64)
        for c in range(4):
            moved = np.einsum("vrc,vc->vr", joint_matrices[joints[:, c]], homogeneous)[:, :3]
            out += wts[:, c : c + 1] * moved
        s += 1
    return out


def node_named(doc: gl.GLTF2, name: str) -> int:
    return next(i for i, n in enumerate(doc.nodes) if n.name == name)


def validate(path: Path) -> dict:
    """The Khronos validator's report of `path` (node + the npm package of package.json)."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("node/npm not installed: the Khronos glTF validator (npm package gltf-validator) cannot run")
    if not (REPO / "node_modules" / "gltf-validator").is_dir():
        pytest.fail("the npm package gltf-validator is not installed: run `npm ci` at the repo root (make test does)")
    result = subprocess.run(["node", "-e", VALIDATE_JS, str(path)], capture_output=True, text=True, cwd=REPO)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)
