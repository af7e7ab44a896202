"""The README's picture: a qualitative panel of the demo's evaluation (ground truth beside ours).

    make demo-picture          # = make demo, then: python docs/overlay_frame.py
    python docs/overlay_frame.py [--root runs/synthetic] [--out docs/overlay_frame.png]

(It lives in docs/, not benchmarks/: `make bench` runs every script there, and this one needs a
finished demo.)

After `make demo` (which ends with the test split's predictions scored and the bundle exported),
this runs `python -m pipeline run stage=evaluate` on the demo's predictions into
`ROOT/demo_picture/` with one panel (`evaluate.qualitative.count=1`: the first frame of the default
rule, docs/evaluation.md "Looking at the hands") and copies that panel here: a column for the
ground truth and one for ours; rows for the projected 2D joints, the mesh overlay and the three
novel viewpoints (left hand blue, right hand red, as in `overlay.mp4`). The demo's frames are
160x128 and its decoder tiny and briefly trained: the picture shows the format, not the accuracy.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=REPO / "runs" / "synthetic", help="the demo's paths.root")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "overlay_frame.png")
    parser.add_argument("--cell-height", type=int, default=200, help="pixels of one panel cell")
    args = parser.parse_args()
    root = args.root.resolve()
    sys.path.insert(0, str(REPO))
    from cache_schema import predictions as preds
    from cache_schema.layout import QUALITATIVE_DIR, RunLayout
    from pipeline.config import load_config

    tap = load_config([f"paths.root={root}"])["decoder"]["tap"]
    predicted = RunLayout(root).predictions(tap) / preds.HANDS
    if not predicted.exists():
        sys.exit(f"{predicted}: no predictions; run `make demo` first (it predicts and scores the test split)")

    out = root / "demo_picture"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    command = [
        sys.executable,
        "-m",
        "pipeline",
        "run",
        "stage=evaluate",
        f"paths.root={root}",
        f"evaluate.output={out}",
        "evaluate.qualitative.count=1",
        f"evaluate.qualitative.cell_height={args.cell_height}",
    ]
    print("$", " ".join(command[1:]), flush=True)
    subprocess.run(command, cwd=REPO, env=env, check=True)

    panels = sorted((out / QUALITATIVE_DIR).glob("01_*.png"))
    if not panels:
        sys.exit(f"{out / QUALITATIVE_DIR}: no panel was drawn (does the test split hold a hand?)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(panels[0], args.out)
    print(f"{args.out}: {panels[0].name} of {out / 'report.md'}, {args.out.stat().st_size / 1024:.0f} KB")


if __name__ == "__main__":
    main()
