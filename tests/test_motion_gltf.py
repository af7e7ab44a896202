"""The .glb export (vidihand/motion/gltf.py): valid glTF 2.0, and exact MANO when evaluated from the file alone.

The evaluator below reads nothing but the file (pygltflib): node TRS at a keyframe from the
animation's samplers, world matrices down the node tree, skin matrices = world · inverse bind,
morphed positions = base + Σ weight · target, then linear blend skinning over every
JOINTS_n / WEIGHTS_n set. What it gives must be the project's MANO vertices (the table's).
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pygltflib as gl
import pytest
from motion_fixtures import ABSENT, CAMERA, MISSING, posed_table, synthetic_models, table_rows

from cache_schema import tables
from vidihand.motion.gltf import intrinsics_to_perspective, morph_target_names, write_glb
from vidihand.motion.rotations import quaternion_xyzw_to_matrix
from vidihand.motion.skeleton import OPENCV_TO_YUP
from vidihand.motion.tracks import hand_tracks

REPO = Path(__file__).resolve().parents[1]
VALIDATE_JS = (
    "const v = require('gltf-validator'); const fs = require('fs');"
    "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1])), {maxIssues: 1000})"
    ".then(r => console.log(JSON.stringify(r))).catch(e => { console.error(String(e)); process.exit(3); });"
)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    return synthetic_models(tmp_path_factory.mktemp("mano"))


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


# --------------------------------------------------------------------------- tests


def validate(path: Path) -> dict:
    """The Khronos validator's report of `path` (node + the npm package of package.json)."""
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("node/npm not installed: the Khronos glTF validator (npm package gltf-validator) cannot run")
    if not (REPO / "node_modules" / "gltf-validator").is_dir():
        pytest.fail("the npm package gltf-validator is not installed: run `npm ci` at the repo root (make test does)")
    result = subprocess.run(["node", "-e", VALIDATE_JS, str(path)], capture_output=True, text=True, cwd=REPO)
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


@pytest.mark.parametrize("constant_betas", [False, True], ids=["betas_per_frame", "betas_constant"])
def test_glb_passes_the_khronos_validator_and_reproduces_mano(models, tmp_path, constant_betas):
    frames = 10
    times = 0.25 + np.arange(frames) / 30.0
    table = posed_table(models, frames, seed=1, constant_betas=constant_betas, times=times)
    path = write_glb(tmp_path / "hands.glb", hand_tracks(table, 0.5), models, CAMERA)

    report = validate(path)
    assert report["issues"]["numErrors"] == 0, json.dumps(report["issues"]["messages"][:20], indent=1)
    assert report["issues"]["numWarnings"] == 0, json.dumps(report["issues"]["messages"][:20], indent=1)

    doc = gl.GLTF2().load(str(path))
    vertices = tables.hand_array(table, "vertices")
    worst = 0.0
    for side in ("left", "right"):
        rows = table_rows(table, side)
        mesh_node = node_named(doc, f"{side}_hand")
        assert doc.meshes[doc.nodes[mesh_node].mesh].extras["targetNames"] == morph_target_names()
        for k in (0, 1, 4, 6, 9):  # keyframe k is frame k
            if k in MISSING[side] or k in ABSENT[side]:  # hidden (scale 0): the next test
                continue
            expected = vertices[rows[k]] @ OPENCV_TO_YUP.T  # camera frame → glTF world
            got = evaluate_mesh(doc, mesh_node, k)
            worst = max(worst, np.abs(got - expected).max())
    assert worst < 1e-4, f"glb vs MANO: {worst * 1000:.4f} mm"  # the bound, 0.1 mm
    assert worst < 2e-6  # what float32 storage allows; measured ≈ 3e-7 m

    # Animated bone translations only where the shape changes over the video
    (animation,) = doc.animations
    moved = {doc.nodes[c.target.node].name for c in animation.channels if c.target.path == "translation"}
    assert ("left_index1" in moved) is (not constant_betas)
    assert {"left_wrist", "right_wrist"} <= moved
    np.testing.assert_allclose(accessor_array(doc, animation.samplers[0].input), times, rtol=1e-6)


def test_absent_frames_hide_the_hand_and_the_camera_is_the_videos(models, tmp_path):
    table = posed_table(models, 10, seed=2)
    path = write_glb(tmp_path / "hands.glb", hand_tracks(table, 0.5, fps=30.0), models, CAMERA)
    doc = gl.GLTF2().load(str(path))
    (animation,) = doc.animations
    for side in ("left", "right"):
        wrist = node_named(doc, f"{side}_wrist")
        (ch,) = [c for c in animation.channels if c.target.node == wrist and c.target.path == "scale"]
        assert animation.samplers[ch.sampler].interpolation == "STEP"
        scale = accessor_array(doc, animation.samplers[ch.sampler].output)[:, 0]
        hidden = set(ABSENT[side]) | set(MISSING[side])
        assert [int(t) for t in np.flatnonzero(scale == 0)] == sorted(hidden)
        assert np.all(scale[[t for t in range(10) if t not in hidden]] == 1)
    (camera,) = doc.cameras
    assert camera.perspective.yfov == pytest.approx(2 * np.arctan(480 / (2 * 500.0)))
    assert camera.perspective.aspectRatio == pytest.approx(640 * 500.0 / (480 * 520.0))
    cam_node = doc.nodes[node_named(doc, "video_camera")]
    assert cam_node.camera == 0 and cam_node.rotation is None and cam_node.translation is None


def test_the_glTF_camera_projects_like_the_pinhole_camera():
    """A point on the image's top-right corner ray lands on the glTF frustum's corner."""
    cam = {"fx": 400.0, "fy": 450.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480}
    p = intrinsics_to_perspective(cam)
    x, y, z = (640 - 320) / 400.0, (0 - 240) / 450.0, 1.0  # OpenCV ray through pixel (640, 0)
    gx, gy, gz = np.array([x, y, z]) @ OPENCV_TO_YUP.T
    ndc_y = gy / (-gz * np.tan(p["yfov"] / 2))
    ndc_x = gx / (-gz * np.tan(p["yfov"] / 2) * p["aspectRatio"])
    assert (ndc_x, ndc_y) == pytest.approx((1.0, 1.0))
