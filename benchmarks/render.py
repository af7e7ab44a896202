"""Overlay rendering speed: ms per 480×672 frame with two hands, on one CPU core.

    python benchmarks/render.py [--frames 60]

Prints the median and 90th percentile ms per frame (wall and CPU time) for the rasterizer alone, the mesh overlay and
the skeleton overlay, and each as a ratio of the 20 ms budget (issue #3). Hands are the
synthetic MANO pair in egocentric poses at 0.3–0.5 m (large on screen: the expensive case).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, before numpy/torch start thread pools

import argparse
import tempfile
import time

import numpy as np
import torch

from vidihand.hands.geometry import axis_angle_to_matrix
from vidihand.hands.mano import load_hand_models
from vidihand.hands.render import draw_mesh_overlay, draw_skeleton_overlay, rasterize
from vidihand.hands.synthetic import write_synthetic_mano

BUDGET_MS = 20.0
H, W = 480, 672
K = (560.0, 560.0, 336.0, 240.0)


def scenes(models, n: int, seed: int = 0):
    """n frames of two posed hands in the camera frame: [(side, vertices, joints), …] per frame."""
    rng = np.random.default_rng(seed)
    base = {
        "right": axis_angle_to_matrix(np.array([1.2, 0.0, 0.0])) @ axis_angle_to_matrix(np.array([0, 0, -1.57])),
        "left": axis_angle_to_matrix(np.array([1.2, 0.0, 0.0])) @ axis_angle_to_matrix(np.array([0, 0, 1.57])),
    }
    out = []
    for _ in range(n):
        frame = []
        for side, x in (("left", -0.09), ("right", 0.09)):
            go = axis_angle_to_matrix(rng.normal(scale=0.3, size=3)) @ base[side]
            hp = axis_angle_to_matrix(rng.normal(scale=0.3, size=(15, 3)))
            with torch.no_grad():
                o = models[side](
                    torch.from_numpy(go[None]), torch.from_numpy(hp[None]), torch.from_numpy(rng.normal(size=(1, 10)))
                )
            t = np.array([x, 0.06, rng.uniform(0.3, 0.5)])
            frame.append((side, o.vertices[0].numpy() + t, o.joints[0].numpy() + t))
        out.append(frame)
    return out


def timed(fn, items) -> tuple[np.ndarray, np.ndarray]:
    """Wall and CPU (process) ms per item; on a shared machine CPU time is the steadier figure."""
    wall, cpu = [], []
    for item in items:
        t0, c0 = time.perf_counter(), time.process_time()
        fn(item)
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return np.asarray(wall), np.asarray(cpu)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=60)
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        models = load_hand_models(write_synthetic_mano(tmp))
    faces = {side: m.faces for side, m in models.items()}
    frames = scenes(models, args.frames)
    background = np.random.default_rng(1).integers(0, 255, (H, W, 3), dtype=np.uint8)
    all_faces = np.concatenate([faces["left"], faces["right"] + 778])

    def raster_only(frame):
        rasterize(np.concatenate([frame[0][1], frame[1][1]]), all_faces, K, H, W)

    def mesh(frame):
        draw_mesh_overlay(background, [(s, v) for s, v, _ in frame], faces, K)

    def skeleton(frame):
        draw_skeleton_overlay(background, [(s, j) for s, _, j in frame], K)

    mesh(frames[0])  # warm-up (allocator, first-call imports)
    covered = np.mean([len(rasterize(np.concatenate([f[0][1], f[1][1]]), all_faces, K, H, W).pixels) for f in frames])
    print(f"{args.frames} frames of {H}x{W}, two hands, mean {covered:.0f} hand pixels per frame, one thread")
    print(
        f"{'':18s}{'wall med':>10s}{'wall p90':>10s}{'cpu med':>10s}{'cpu p90':>10s}{'cpu min':>10s}"
        f"{'cpu med / 20 ms':>18s}"
    )
    for name, fn in (("rasterize", raster_only), ("mesh overlay", mesh), ("skeleton overlay", skeleton)):
        wall, cpu = timed(fn, frames)
        print(
            f"{name:18s}{np.median(wall):10.2f}{np.percentile(wall, 90):10.2f}{np.median(cpu):10.2f}"
            f"{np.percentile(cpu, 90):10.2f}{cpu.min():10.2f}{np.median(cpu) / BUDGET_MS:18.2f}"
        )


if __name__ == "__main__":
    main()
