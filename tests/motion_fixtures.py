"""Fixtures of the motion-export tests (tests/test_motion_*.py): a hands table posed by the synthetic MANO pair."""

from __future__ import annotations

import numpy as np
import torch

from cache_schema import tables
from vidihand.conventions import SIDES
from vidihand.hands.geometry import axis_angle_to_matrix
from vidihand.hands.mano import load_hand_models
from vidihand.hands.synthetic import write_synthetic_mano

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
