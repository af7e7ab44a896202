"""Both hands as exact MANO in one glTF 2.0 binary (.glb): skinned meshes, morph targets, an animation, the camera.

Exact MANO, not an approximation. MANO poses a vertex as skin(T + S·β + P·vec(R − I)); glTF's
skinning applies the joint matrices to the morphed mesh, so each hand is one mesh whose base
positions are MANO's template T and whose 145 morph targets are

    0…9     the shape blend shapes S[:, :, s], weight β_s                       ("beta_s")
    10…144  the pose-corrective blend shapes P[:, :, 9·(j−1) + 3·r + c], weight (R_j − I)[r, c]
            of joint j = 1…15 (MANO's pose feature, `vidihand.hands.mano.pose_feature`)
                                                                              ("pose_j_rc")

with the weights animated per frame. The skeleton is MANO's 16 joints in its kinematic tree,
bound at the track's mean shape; each joint's local transform per frame is solved so that
world · inverse bind equals MANO's own skinning transform of that frame (`skeleton.py`), which
keeps the result exact when β changes from frame to frame. All MANO skinning weights are
written (as many JOINTS_n / WEIGHTS_n sets of four as the widest vertex needs, largest first).

Axes. The project's camera frame is OpenCV's (x right, y down, z forward); glTF's world is
y up with a camera looking down its −z. The hands are written in the glTF world
p_gltf = diag(1, −1, −1) · p_camera (a half turn about x), so the glTF camera node sits at the
origin with the identity rotation and sees what the video's camera saw. Its yfov is
2·atan(height / (2·fy)) and its aspect ratio (width·fy) / (height·fx); glTF has no principal
point, so (cx, cy) are kept in the camera's `extras` with the rest of the intrinsics.

Time. Keyframes are the video's frame times (seconds). Rotations and translations are LINEAR
(slerp for rotations), morph weights LINEAR: exact at the keyframes. A hand that is absent in a
frame has its wrist scaled to 0 there (STEP), which hides the whole mesh.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pygltflib as gl

from vidihand.conventions import MANO_PARENTS, SIDES
from vidihand.hands.mano import HandModel, pose_feature
from vidihand.motion.rotations import matrix_to_quaternion_xyzw, nearest_rotation
from vidihand.motion.skeleton import (
    JOINT_NAMES,
    OPENCV_TO_YUP,
    joint_node_transforms,
    model_array,
    rest_joints,
    skin_transforms,
)
from vidihand.motion.tracks import HandTrack

SIDE_COLOURS = {"left": [0.35, 0.55, 0.95, 1.0], "right": [0.95, 0.45, 0.35, 1.0]}
NUM_SHAPE_TARGETS = 10
NUM_POSE_TARGETS = 135
# a joint's local translation that moves less than this over the video is written once, not animated
STATIC_TOLERANCE_M = 1e-9


def morph_target_names() -> list[str]:
    """The 145 morph target names in order: beta_0…beta_9, then pose_{joint}_{row}{col}."""
    shape = [f"beta_{s}" for s in range(NUM_SHAPE_TARGETS)]
    pose = [f"pose_{JOINT_NAMES[j]}_{r}{c}" for j in range(1, 16) for r in range(3) for c in range(3)]
    return shape + pose


def morph_weights(track: HandTrack) -> np.ndarray:
    """[T, 145] the morph weights of each frame: β, then vec(R_j − I) of joints 1…15."""
    import torch

    feature = pose_feature(torch.from_numpy(track.rotations)).numpy()
    return np.concatenate([track.betas, feature], axis=1)


def intrinsics_to_perspective(camera: dict) -> dict:
    """glTF perspective parameters of a pinhole camera {fx, fy, cx, cy, width, height} (pixels)."""
    w, h, fx, fy = (float(camera[k]) for k in ("width", "height", "fx", "fy"))
    return {"yfov": float(2 * np.arctan(h / (2 * fy))), "aspectRatio": float(w * fy / (h * fx))}


class _Buffer:
    """The one binary buffer of the .glb, with its buffer views and accessors (4-byte aligned)."""

    def __init__(self, doc: gl.GLTF2):
        self.doc, self.chunks, self.length = doc, [], 0

    def add(self, array: np.ndarray, kind: str, target: int | None = None, bounds: bool = False) -> int:
        """Append `array` (float32, uint16 or uint8, rows = elements) as one accessor; return its index."""
        component = {np.dtype(np.float32): gl.FLOAT, np.dtype(np.uint16): gl.UNSIGNED_SHORT}.get(
            array.dtype, gl.UNSIGNED_BYTE
        )
        data = np.ascontiguousarray(array).tobytes()
        self.doc.bufferViews.append(
            gl.BufferView(buffer=0, byteOffset=self.length, byteLength=len(data), target=target)
        )
        self.chunks.append(data + b"\0" * (-len(data) % 4))
        self.length += len(self.chunks[-1])
        rows = array.reshape(array.shape[0], -1) if array.ndim > 1 else array[:, None]
        accessor = gl.Accessor(
            bufferView=len(self.doc.bufferViews) - 1, componentType=component, count=int(array.shape[0]), type=kind
        )
        if bounds:
            accessor.min = [float(x) for x in rows.min(axis=0)]
            accessor.max = [float(x) for x in rows.max(axis=0)]
        self.doc.accessors.append(accessor)
        return len(self.doc.accessors) - 1

    def blob(self) -> bytes:
        return b"".join(self.chunks)


def _skinning_sets(weights: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """MANO's dense [V, 16] weights as JOINTS_n (uint8 [V, 4]) / WEIGHTS_n (float32 [V, 4]) sets.

    Largest weight first, so a viewer that reads only the first set (three.js) gets the
    dominant four; as many sets as the vertex with the most non-zero weights needs.
    """
    order = np.argsort(-weights, axis=1, kind="stable")
    sorted_w = np.take_along_axis(weights, order, axis=1)
    width = int((weights > 0).sum(axis=1).max())
    sets = -(-width // 4)
    joints, values = [], []
    for s in range(sets):
        j = order[:, 4 * s : 4 * s + 4].astype(np.uint8)
        w = sorted_w[:, 4 * s : 4 * s + 4].astype(np.float32)
        j[w == 0] = 0  # an unused slot points at joint 0 with weight 0
        joints.append(j)
        values.append(w)
    return joints, values


def _add_hand(doc: gl.GLTF2, buf: _Buffer, model: HandModel, track: HandTrack, times_acc: int, animation) -> list[int]:
    """One hand's joints, skinned mesh and animation channels; returns its scene root nodes."""
    side = track.side
    T = len(track.frames)
    rotations = nearest_rotation(track.rotations)
    bind_betas = track.reference_betas()
    bind_joints = rest_joints(model, bind_betas)  # [16, 3]
    skin = skin_transforms(model, rotations, track.betas, track.wrist)
    local_R, local_t = joint_node_transforms(skin, bind_joints)
    # The root's transform is relative to the camera frame; the glTF world is that frame turned about x.
    local_R[:, 0] = OPENCV_TO_YUP @ local_R[:, 0]
    local_t[:, 0] = local_t[:, 0] @ OPENCV_TO_YUP.T
    quats = matrix_to_quaternion_xyzw(local_R)  # [T, 16, 4]
    rest = int(np.flatnonzero(track.present)[0]) if track.present.any() else 0  # the nodes' default pose

    # 1. Joint nodes in MANO's tree
    first = len(doc.nodes)
    for j, name in enumerate(JOINT_NAMES):
        children = [first + c for c in range(16) if MANO_PARENTS[c] == j]
        doc.nodes.append(
            gl.Node(
                name=f"{side}_{name}",
                rotation=[float(x) for x in quats[rest, j]],
                translation=[float(x) for x in local_t[rest, j]],
                children=children or None,
            )
        )
    joint_ids = list(range(first, first + 16))

    # 2. The mesh: template, skinning weights, faces, 145 morph targets
    attributes = gl.Attributes(
        POSITION=buf.add(model_array(model, "v_template").astype(np.float32), gl.VEC3, gl.ARRAY_BUFFER, bounds=True)
    )
    for s, (j, w) in enumerate(zip(*_skinning_sets(model_array(model, "weights")))):
        setattr(attributes, f"JOINTS_{s}", buf.add(j, gl.VEC4, gl.ARRAY_BUFFER))
        setattr(attributes, f"WEIGHTS_{s}", buf.add(w, gl.VEC4, gl.ARRAY_BUFFER))
    indices = buf.add(model.faces.reshape(-1).astype(np.uint16), gl.SCALAR, gl.ELEMENT_ARRAY_BUFFER)
    blend = np.concatenate([model_array(model, "shapedirs"), model_array(model, "posedirs")], axis=2)  # [V, 3, 145]
    targets = [
        gl.Attributes(POSITION=buf.add(blend[:, :, k].astype(np.float32), gl.VEC3, gl.ARRAY_BUFFER, bounds=True))
        for k in range(blend.shape[2])
    ]
    doc.materials.append(
        gl.Material(
            name=f"{side}_skin",
            pbrMetallicRoughness=gl.PbrMetallicRoughness(
                baseColorFactor=SIDE_COLOURS[side], metallicFactor=0.0, roughnessFactor=0.8
            ),
            doubleSided=True,  # MANO's wrist is open
        )
    )
    weights = morph_weights(track)
    default = np.concatenate([bind_betas, np.zeros(NUM_POSE_TARGETS)])
    doc.meshes.append(
        gl.Mesh(
            name=f"{side}_hand",
            primitives=[
                gl.Primitive(attributes=attributes, indices=indices, targets=targets, material=len(doc.materials) - 1)
            ],
            weights=[float(x) for x in default],
            extras={"targetNames": morph_target_names()},  # the names Blender and three.js show
        )
    )
    inverse_bind = np.tile(np.eye(4), (16, 1, 1))
    inverse_bind[:, :3, 3] = -bind_joints
    ibm = buf.add(inverse_bind.transpose(0, 2, 1).reshape(16, 16).astype(np.float32), gl.MAT4)  # column-major
    doc.skins.append(gl.Skin(name=f"{side}_skeleton", joints=joint_ids, skeleton=joint_ids[0], inverseBindMatrices=ibm))
    mesh_node = len(doc.nodes)
    doc.nodes.append(
        gl.Node(
            name=f"{side}_hand",
            mesh=len(doc.meshes) - 1,
            skin=len(doc.skins) - 1,
            extras={"bind_betas": [float(x) for x in bind_betas]},
        )
    )

    # 3. Animation: every rotation, the root's translation (and the others' where β moves them),
    # the morph weights, and the wrist's scale as presence
    def channel(node: int, path: str, values: np.ndarray, kind: str, interpolation: str = gl.ANIM_LINEAR):
        output = buf.add(values.astype(np.float32), kind)
        animation.samplers.append(gl.AnimationSampler(input=times_acc, output=output, interpolation=interpolation))
        animation.channels.append(
            gl.AnimationChannel(
                sampler=len(animation.samplers) - 1, target=gl.AnimationChannelTarget(node=node, path=path)
            )
        )

    for j in range(16):
        channel(joint_ids[j], "rotation", quats[:, j], gl.VEC4)
        if j == 0 or np.abs(local_t[:, j] - local_t[:1, j]).max() > STATIC_TOLERANCE_M:
            channel(joint_ids[j], "translation", local_t[:, j], gl.VEC3)
    channel(mesh_node, "weights", weights.reshape(-1), gl.SCALAR)
    scale = np.repeat(track.present.astype(np.float64)[:, None], 3, axis=1)
    channel(joint_ids[0], "scale", scale, gl.VEC3, gl.ANIM_STEP)
    assert weights.shape == (T, NUM_SHAPE_TARGETS + NUM_POSE_TARGETS)
    return [joint_ids[0], mesh_node]


def _animate_camera(doc, buf: _Buffer, node: int, poses, times_acc: int, animation) -> None:
    """The camera node follows camera-to-world poses: glTF rotation C·R_wc·C (C = diag(1, −1, −1) turns
    both the world and OpenCV's camera axes into glTF's), translation C·t_wc."""
    R, t = poses
    rotation = OPENCV_TO_YUP @ R @ OPENCV_TO_YUP
    translation = t @ OPENCV_TO_YUP.T
    quats = matrix_to_quaternion_xyzw(rotation)
    doc.nodes[node].rotation = [float(x) for x in quats[0]]
    doc.nodes[node].translation = [float(x) for x in translation[0]]
    for path, values, kind in (("rotation", quats, gl.VEC4), ("translation", translation, gl.VEC3)):
        output = buf.add(values.astype(np.float32), kind)
        animation.samplers.append(gl.AnimationSampler(input=times_acc, output=output, interpolation=gl.ANIM_LINEAR))
        target = gl.AnimationChannelTarget(node=node, path=path)
        animation.channels.append(gl.AnimationChannel(sampler=len(animation.samplers) - 1, target=target))


def write_glb(
    path: str | Path,
    tracks: dict[str, HandTrack],
    hand_models: dict[str, HandModel],
    camera: dict,
    camera_poses: tuple[np.ndarray, np.ndarray] | None = None,
) -> Path:
    """Write both hands' motion as one .glb (module docstring: the morph targets, axes and time).

    Args:
        path: the .glb to write.
        tracks: {side: HandTrack} over the same frames (`tracks.hand_tracks`), in the camera
            frame, or in a world frame when `camera_poses` are given (`world.world_tracks`).
        hand_models: {side: HandModel} the tracks were predicted with.
        camera: {fx, fy, cx, cy, width, height} of the video, pixels.
        camera_poses: camera-to-world (R [T, 3, 3], t [T, 3]) per frame: the camera node moves
            with them (the same half turn about x takes that world to glTF's); None: it stays
            at the origin.

    Returns:
        The path written.
    """
    path = Path(path)
    doc = gl.GLTF2(asset=gl.Asset(generator="vidihand.motion", version="2.0"))
    doc.scene = 0
    buf = _Buffer(doc)
    perspective = intrinsics_to_perspective(camera)
    doc.cameras.append(
        gl.Camera(
            name="video_camera",
            type="perspective",
            perspective=gl.Perspective(znear=0.01, zfar=100.0, **perspective),
            extras={k: float(camera[k]) for k in ("fx", "fy", "cx", "cy", "width", "height")},
        )
    )
    roots = [len(doc.nodes)]
    doc.nodes.append(gl.Node(name="video_camera", camera=0))  # at the origin, looking down −z = the video's +z
    times = next(iter(tracks.values())).times
    times_acc = buf.add(times.astype(np.float32), gl.SCALAR, bounds=True)
    animation = gl.Animation(name="hands")
    if camera_poses is not None:
        _animate_camera(doc, buf, roots[0], camera_poses, times_acc, animation)
    for side in SIDES:
        if side in tracks:
            roots += _add_hand(doc, buf, hand_models[side], tracks[side], times_acc, animation)
    doc.animations.append(animation)
    doc.scenes.append(gl.Scene(name="hands", nodes=roots))
    frame = "OpenCV camera" if camera_poses is None else "trajectory's world"
    steps = np.diff(times)
    doc.extras = {
        "vidihand": {
            "frames": [int(f) for f in next(iter(tracks.values())).frames],
            # in float64: float32 keyframe times at minutes into a video no longer give the rate (fbx.py)
            "frame_rate": float(1.0 / np.median(steps)) if len(steps) and np.median(steps) > 0 else None,
            "axes": f"glTF world = diag(1, -1, -1) * the {frame} frame (metres)",
            "morph_targets": "beta_0..9 (weight = MANO beta), then pose_{joint}_{rc} (weight = (R_joint - I)[r, c])",
        }
    }
    blob = buf.blob()
    doc.buffers.append(gl.Buffer(byteLength=len(blob)))
    doc.set_binary_blob(blob)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    doc.save_binary(str(tmp))
    tmp.replace(path)
    return path
