"""Wall time of `vidihand.evaluation.metrics.evaluate` on a corpus the size of the ARCTIC test split.

291 segments × 81 frames × 2 hands of ground truth (some frames unannotated, some hands off
screen) and a baseline-like prediction table with up to 4 rows per frame (noisy hands, side
swaps, misses, spurious and low-score rows), all with full 778-vertex meshes. Runs on one CPU
core (threads pinned before numpy/torch load). Target: < 30 s.

    .venv/bin/python benchmarks/evaluate.py [--segments 291] [--frames 81] [--seed 0] [--dense]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from cache_schema.tables import cameras_table, hands_table  # noqa: E402
from vidihand.evaluation.metrics import evaluate  # noqa: E402

W, H, FX, CX, CY = 672, 480, 600.0, 336.0, 240.0  # ARCTIC-like egocentric frames after resize


class _FlatHand:
    """Canonical hand for the FN placeholder: 21 joints along the fingers of a flat hand."""

    def __init__(self, sign):
        fingers = np.linspace(-0.04, 0.04, 5)
        joints = [np.zeros(3)] + [[sign * 0.02 * (k + 1) + 0.01, f, 0.0] for f in fingers for k in range(4)]
        self.joints = np.asarray(joints, dtype=np.float64)

    def canonical_joints(self):
        return self.joints


def _rot_x(angle):
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros((len(angle), 3, 3))
    R[:, 0, 0], R[:, 1, 1], R[:, 1, 2], R[:, 2, 1], R[:, 2, 2] = 1.0, c, -s, s, c
    return R


def make_case(segments: int, frames: int, seed: int, dense: bool = False):
    rng = np.random.default_rng(seed)
    seg_ids = [f"arctic/s{k // 12:02d}_seq{k % 12:02d}/{0:06d}" for k in range(segments)]
    cams = cameras_table(
        dict(
            segment_id=s,
            dataset="arctic",
            sequence=s.split("/")[1],
            start_frame=0,
            num_frames=frames,
            fps=30.0,
            width=W,
            height=H,
            fx=FX,
            fy=FX,
            cx=CX,
            cy=CY,
            split="test",
        )
        for s in seg_ids
    )
    vert_template = rng.normal(scale=0.03, size=(778, 3))
    joint_template = rng.normal(scale=0.04, size=(21, 3))
    joint_template[0] = 0.0

    # Ground truth: a smooth wrist trajectory per (segment, side); x drifts so ~5% leave the image.
    n = segments * frames * 2
    seg = np.repeat(np.arange(segments), frames * 2)
    frame = np.tile(np.repeat(np.arange(frames), 2), segments)
    side = np.tile(np.array([0, 1]), segments * frames)
    t = frame / frames
    phase = rng.uniform(0, 2 * np.pi, size=(segments, 2))[seg, side]
    wrist = np.stack(
        [
            (side - 0.5) * 0.3 + 0.25 * np.sin(2 * np.pi * t + phase),
            0.1 + 0.05 * np.cos(2 * np.pi * t + phase),
            0.5 + 0.1 * np.sin(np.pi * t + phase),
        ],
        axis=-1,
    )
    annotated = rng.random(n) > 0.02
    gt_joints = wrist[:, None] + joint_template
    gt_verts = wrist[:, None] + vert_template
    angle = rng.uniform(-np.pi, np.pi, n)
    c, s_ = np.cos(angle), np.sin(angle)
    eye = np.zeros((n, 3, 3))  # wrist rotations about the optical axis
    eye[:, 0, 0], eye[:, 0, 1], eye[:, 1, 0], eye[:, 1, 1], eye[:, 2, 2] = c, -s_, s_, c, 1.0
    sides = np.array(["left", "right"])
    gt = hands_table(
        [seg_ids[s] for s in seg[annotated]],
        frame[annotated],
        sides[side[annotated]],
        joints3d=list(gt_joints[annotated]),
        vertices=list(gt_verts[annotated]),
        global_orient=list(eye[annotated]),
    )

    # Predictions: per GT hand 0 (miss), 1 or 2 rows; 3% side swaps, 10% low scores.
    # (--dense: exactly 2 rows per GT hand, i.e. 4 rows in every frame: the worst case.)
    copies = np.full(n, 2) if dense else rng.choice([0, 1, 2], size=n, p=[0.06, 0.84, 0.10])
    src = np.repeat(np.arange(n), copies)
    m = len(src)
    noise = rng.normal(scale=0.01, size=(m, 1, 3))
    pred_side = np.where(rng.random(m) < 0.03, 1 - side[src], side[src])
    score = np.where(rng.random(m) < 0.10, rng.uniform(0, 0.5, m), rng.uniform(0.5, 1.0, m)).astype(np.float32)
    pred = hands_table(
        [seg_ids[s] for s in seg[src]],
        frame[src],
        sides[pred_side],
        joints3d=list(gt_joints[src] + noise + rng.normal(scale=0.005, size=(m, 21, 3))),
        vertices=list(gt_verts[src] + noise),
        global_orient=list(eye[src] @ _rot_x(rng.normal(scale=0.1, size=m))),
        score=score,
    )
    return gt, pred, cams


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--segments", type=int, default=291)
    parser.add_argument("--frames", type=int, default=81)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--dense", action="store_true", help="4 prediction rows in every frame")
    args = parser.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    gt, pred, cams = make_case(args.segments, args.frames, args.seed, args.dense)
    t1 = time.perf_counter()
    models = {"left": _FlatHand(-1.0), "right": _FlatHand(1.0)}
    metrics = evaluate(gt, pred, cams, models)
    t2 = time.perf_counter()
    per_frame = np.unique(
        np.char.add(
            np.asarray(pred.column("segment_id").to_pylist(), dtype=str), pred.column("frame").to_numpy().astype(str)
        ),
        return_counts=True,
    )[1].max()
    print(
        f"case: {gt.num_rows} ground-truth rows, {pred.num_rows} prediction rows "
        f"(at most {per_frame} per frame), built in {t1 - t0:.1f} s"
    )
    print("metrics:", {k: (round(v, 4) if isinstance(v, float) else v) for k, v in metrics.items() if k != "per_side"})
    print(f"evaluate wall time: {t2 - t1:.2f} s (one core; target < 30 s)")


if __name__ == "__main__":
    main()
