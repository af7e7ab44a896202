"""One hand's motion as BVH (Biovision hierarchy), for motion tools that take BVH; and a small BVH reader.

The skeleton is MANO's 16 joints in its kinematic tree (names `{side}_{joint}`, `skeleton.py`),
each finger chain ending in an End Site at its fingertip vertex. Bone offsets are MANO's rest
joints at the track's mean shape β̄ (BVH has fixed bone lengths: where β changes over the video
the joint positions differ from MANO's by what that change moves them, the rotations do not).

Axes and units: metres; y up, as BVH tools expect — the world is the camera frame turned half a
turn about x, p = diag(1, −1, −1) · p_camera, as in the .glb. The root (wrist) carries the
translation and C·R_wrist; every other joint's rotation is MANO's local rotation itself.
Rotation channels are `Zrotation Xrotation Yrotation` (R = R_z · R_x · R_y, degrees).

Time: BVH has one frame interval, so frames are the video's frames at its median interval; a
video with a variable frame rate keeps its frame count, not its timing (the .glb and .npz keep
the times). BVH has no visibility: an absent hand holds its nearest known pose.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vidihand.conventions import MANO_PARENTS
from vidihand.hands.mano import HandModel
from vidihand.motion.rotations import euler_to_matrix, matrix_to_euler, nearest_rotation
from vidihand.motion.skeleton import JOINT_NAMES, OPENCV_TO_YUP, TIP_OF_JOINT, rest_joints, shaped_vertices
from vidihand.motion.tracks import HandTrack

ROTATION_ORDER = "ZXY"


def frame_interval(times: np.ndarray) -> float:
    """The median interval of the frame times (1/30 s for a single frame)."""
    return float(np.median(np.diff(times))) if len(times) > 1 else 1.0 / 30.0


def write_bvh(path: str | Path, track: HandTrack, model: HandModel) -> Path:
    """Write one hand's BVH (module docstring); returns the path."""
    path = Path(path)
    bind = rest_joints(model, track.reference_betas())  # [16, 3]
    verts = shaped_vertices(model, track.reference_betas())
    rotations = nearest_rotation(track.rotations)  # [T, 16, 3, 3]
    rotations[:, 0] = OPENCV_TO_YUP @ rotations[:, 0]
    root = track.wrist @ OPENCV_TO_YUP.T  # [T, 3]
    angles = matrix_to_euler(rotations, ROTATION_ORDER)  # [T, 16, 3]
    axes = " ".join(f"{a}rotation" for a in ROTATION_ORDER)

    lines = ["HIERARCHY"]

    def joint(j: int, depth: int) -> None:
        pad = "  " * depth
        offset = np.zeros(3) if j == 0 else bind[j] - bind[MANO_PARENTS[j]]
        lines.append(f"{pad}{'ROOT' if j == 0 else 'JOINT'} {track.side}_{JOINT_NAMES[j]}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {offset[0]:.8f} {offset[1]:.8f} {offset[2]:.8f}")
        channels = f"6 Xposition Yposition Zposition {axes}" if j == 0 else f"3 {axes}"
        lines.append(f"{pad}  CHANNELS {channels}")
        for child in (c for c in range(16) if MANO_PARENTS[c] == j):
            joint(child, depth + 1)
        if j in TIP_OF_JOINT:
            tip = verts[TIP_OF_JOINT[j]] - bind[j]
            lines.extend(
                [
                    f"{pad}  End Site",
                    pad + "  {",
                    f"{pad}    OFFSET {tip[0]:.8f} {tip[1]:.8f} {tip[2]:.8f}",
                    pad + "  }",
                ]
            )
        lines.append(pad + "}")

    joint(0, 0)
    order = _depth_first()  # channel order in a frame = the joints' order in the hierarchy
    lines += ["MOTION", f"Frames: {len(track.frames)}", f"Frame Time: {frame_interval(track.times):.8f}"]
    for t in range(len(track.frames)):
        values = [*(f"{x:.8f}" for x in root[t])] + [f"{a:.6f}" for j in order for a in angles[t, j]]
        lines.append(" ".join(values))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(path)
    return path


def _depth_first(j: int = 0) -> list[int]:
    out = [j]
    for child in (c for c in range(16) if MANO_PARENTS[c] == j):
        out += _depth_first(child)
    return out


# --------------------------------------------------------------------------- reading


@dataclass
class BvhJoint:
    name: str
    parent: int  # index into BvhMotion.joints, −1 for the root
    offset: np.ndarray  # [3]
    channels: list[str] = field(default_factory=list)
    end_site: np.ndarray | None = None  # [3] offset of its End Site, if it has one


@dataclass
class BvhMotion:
    joints: list[BvhJoint]
    frame_time: float
    values: np.ndarray  # [frames, total channels]

    def channel_values(self, j: int) -> dict[str, np.ndarray]:
        """{channel name: [frames]} of joint j."""
        start = sum(len(joint.channels) for joint in self.joints[:j])
        return {name: self.values[:, start + k] for k, name in enumerate(self.joints[j].channels)}

    def local_rotations(self, j: int) -> np.ndarray:
        """[frames, 3, 3] joint j's rotation: the product of its rotation channels in their order."""
        channels = self.channel_values(j)
        axes = [name[0] for name in self.joints[j].channels if name.endswith("rotation")]
        angles = np.stack([channels[f"{a}rotation"] for a in axes], axis=-1)
        return euler_to_matrix(angles, "".join(axes))

    def positions(self, j: int) -> np.ndarray:
        """[frames, 3] joint j's position channels (its OFFSET where it has none)."""
        channels = self.channel_values(j)
        offset = self.joints[j].offset
        return np.stack(
            [channels.get(f"{a}position", np.full(len(self.values), offset[i])) for i, a in enumerate("XYZ")], -1
        )


def read_bvh(path: str | Path) -> BvhMotion:
    """Parse a BVH file: its hierarchy (joints, offsets, channels, end sites) and its frames."""
    tokens = re.findall(r"[^\s{}]+|[{}]", Path(path).read_text())
    pos = 0

    def take() -> str:
        nonlocal pos
        pos += 1
        return tokens[pos - 1]

    def expect(word: str) -> None:
        got = take()
        if got.upper() != word.upper():
            raise ValueError(f"{path}: expected {word!r} in the BVH, found {got!r} (token {pos})")

    joints: list[BvhJoint] = []

    def parse_joint(parent: int) -> None:
        name = take()
        expect("{")
        index = len(joints)
        joints.append(BvhJoint(name, parent, np.zeros(3)))
        while True:
            word = take()
            if word == "}":
                return
            if word.upper() == "OFFSET":
                joints[index].offset = np.array([float(take()) for _ in range(3)])
            elif word.upper() == "CHANNELS":
                joints[index].channels = [take() for _ in range(int(take()))]
            elif word.upper() == "JOINT":
                parse_joint(index)
            elif word.upper() == "END":
                take()  # "Site"
                expect("{")
                expect("OFFSET")
                joints[index].end_site = np.array([float(take()) for _ in range(3)])
                expect("}")
            else:
                raise ValueError(f"{path}: unexpected {word!r} in joint {name}")

    expect("HIERARCHY")
    expect("ROOT")
    parse_joint(-1)
    expect("MOTION")
    expect("Frames:")
    frames = int(take())
    expect("Frame")
    expect("Time:")
    frame_time = float(take())
    width = sum(len(j.channels) for j in joints)
    values = np.array([float(x) for x in tokens[pos:]], dtype=np.float64)
    if values.size != frames * width:
        raise ValueError(f"{path}: {values.size} motion values, expected {frames} frames × {width} channels")
    return BvhMotion(joints, frame_time, values.reshape(frames, width))
