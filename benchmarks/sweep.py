"""Wall time of a 4-job decoder sweep (four taps of one cache), concurrent against serial.

Both sweeps run the same jobs through the CLI on a private local Ray of `--cpus` CPUs, one CPU
per job, from copies of one cache (segments and the four taps' features, made first and not
timed): once with `sweep.max_concurrent=1` (one job at a time, what Hydra's basic launcher did)
and once with no limit (as many as fit). Each sweep's time includes its jobs' start-up,
training, predict, evaluate and export.

python benchmarks/sweep.py [--cpus N (default: this machine's)] [--steps 60]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
TAPS = ("L8_s2", "L15_s2", "L22_s2", "L29_s2")


def small(steps: int) -> list[str]:
    return [
        "dataset.kwargs.num_sequences=4",
        "dataset.kwargs.frames_per_sequence=9",
        "dataset.kwargs.width=80",
        "dataset.kwargs.height=64",
        "dataset.kwargs.test_fraction=0.25",
        "dataset.segment.num_frames=9",
        "dataset.preprocess.height=64",
        "extract.sampler.num_steps=3",
        f"extract.taps=[{','.join(TAPS)}]",
        "decoder.train.batch_size=2",
        f"decoder.train.steps={steps}",
        "decoder.train.checkpoint_every=20",
        "finetune.enabled=false",
    ]


def cli(*args: str) -> float:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    started = time.perf_counter()
    result = subprocess.run(
        [sys.executable, "-m", "pipeline", *args], cwd=REPO, env=env, capture_output=True, text=True
    )
    seconds = time.perf_counter() - started
    if result.returncode != 0:
        raise SystemExit(f"{' '.join(args[:3])}... failed (exit {result.returncode}):\n{result.stderr[-3000:]}")
    return seconds


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--cpus", type=int, default=os.cpu_count(), help="CPUs of the local Ray both sweeps run on")
    parser.add_argument("--steps", type=int, default=60, help="training steps per decoder")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="vidihand-bench-sweep-"))
    common = ["ray.address=null", f"ray.num_cpus={args.cpus}", *small(args.steps)]
    try:
        cache = work / "cache"
        for stage in ("decode", "extract"):
            cli("run", f"stage={stage}", f"paths.root={cache}", *common)
        times = {}
        for name, limit in (("serial", ["sweep.max_concurrent=1"]), ("concurrent", [])):
            root = work / name
            shutil.copytree(cache, root)
            times[name] = cli("run", "-m", f"decoder.tap={','.join(TAPS)}", f"paths.root={root}", *common, *limit)
            jobs = json.loads((root / "sweep.json").read_text())["jobs"]
            assert [j["state"] for j in jobs] == ["done"] * len(TAPS), jobs
        print(
            f"4-job decoder sweep ({args.steps} steps each, 1 CPU per job) on a local Ray of {args.cpus} CPUs, "
            f"machine with {os.cpu_count()} CPUs:"
        )
        print(f"  serial (sweep.max_concurrent=1): {times['serial']:.1f} s")
        print(f"  concurrent (no limit):           {times['concurrent']:.1f} s")
        print(f"  ratio serial / concurrent:       {times['serial'] / times['concurrent']:.2f}x")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
