"""Decode throughput (frames/s) with 1 vs 2 Ray workers on the same videos, same process.

python benchmarks/decode.py [--videos 8] [--frames 162] [--size 640x480]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import ray

from pipeline.config import load_config
from pipeline.context import RunContext
from pipeline.runtime import Runtime
from stages.decode import DecodeStage
from vidihand.sources.clips import write_clip


def decode_once(inputs: Path, root: Path, workers: int) -> float:
    cfg = load_config(
        [
            "dataset=video",
            f"dataset.kwargs.inputs=[{inputs}]",
            f"paths.root={root}",
            f"ray.num_cpus={workers}",
            "dataset.segment.num_frames=81",
        ]
    )
    runtime = Runtime(cfg["ray"])
    runtime.start()
    stage = DecodeStage()
    started = time.perf_counter()
    code = stage.run(RunContext(cfg), runtime)
    seconds = time.perf_counter() - started
    runtime.shutdown()
    assert code == 0
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--videos", type=int, default=8)
    parser.add_argument("--frames", type=int, default=162)
    parser.add_argument("--size", default="640x480")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    work = Path(tempfile.mkdtemp(prefix="vidihand-bench-decode-"))
    try:
        for i in range(args.videos):
            write_clip(work / "in" / f"v{i}.mp4", args.frames, width, height, seed=i)
        frames = args.videos * (args.frames // 81) * 81
        results = {}
        for workers in (1, 2):
            seconds = decode_once(work / "in", work / f"out{workers}", workers)
            results[workers] = frames / seconds
        print(f"decode {args.videos} videos x {args.frames} frames {width}x{height} -> height 480, T=81")
        for workers, fps in results.items():
            print(f"  {workers} worker(s): {fps:8.1f} frames/s")
        print(f"  speed-up 2 vs 1: {results[2] / results[1]:.2f}x")
    finally:
        shutil.rmtree(work, ignore_errors=True)
        if ray.is_initialized():
            ray.shutdown()


if __name__ == "__main__":
    main()
