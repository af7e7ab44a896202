"""The README's picture: a qualitative panel of the demo's evaluation (ground truth beside ours).

    make demo-picture          # = make demo, then: python docs/overlay_frame.py
    python docs/overlay_frame.py [--root runs/synthetic] [--out docs/overlay_frame.png] [--max-kb 290]

(It lives in docs/, not benchmarks/: `make bench` runs every script there, and this one needs a
finished demo.)

After `make demo` (which ends with the test split's predictions scored and the bundle exported),
this runs `python -m pipeline run stage=evaluate` on the demo's predictions into
`ROOT/demo_picture/` with one panel (`evaluate.qualitative.count=1`: the first frame of the default
rule, docs/evaluation.md "Looking at the hands") and copies that panel here: a column for the
ground truth and one for ours; rows for the projected 2D joints, the mesh overlay and the three
novel viewpoints (left hand blue, right hand red, as in `overlay.mp4`). The demo's frames are
160x128 and its decoder tiny and briefly trained: the picture shows the format, not the accuracy.

The PNG is committed (the README shows it on a fresh clone), so it is written small: at PNG's
strongest compression and, while it is over `--max-kb`, downscaled by area averaging.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=REPO / "runs" / "synthetic", help="the demo's paths.root")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "overlay_frame.png")
    parser.add_argument("--cell-height", type=int, default=200, help="pixels of one panel cell")
    parser.add_argument("--max-kb", type=int, default=290, help="the most the PNG may weigh, kB")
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
    width, height = write_small_png(panels[0], args.out, args.max_kb * 1000)
    print(
        f"{args.out}: {panels[0].name} of {out / 'report.md'}, {width}x{height}, "
        f"{args.out.stat().st_size / 1000:.0f} kB"
    )


def write_small_png(source: Path, out: Path, max_bytes: int) -> tuple[int, int]:
    """Write `source` to `out` as a PNG of at most `max_bytes` (deflate level 9, then area-downscaled
    steps of 0.85 while it is larger); returns the written (width, height)."""
    import cv2

    image = cv2.imread(str(source), cv2.IMREAD_COLOR)
    if image is None:
        sys.exit(f"{source}: not a readable image")
    while True:
        ok, encoded = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        if not ok:
            sys.exit(f"{source}: could not encode a PNG")
        if encoded.size <= max_bytes or min(image.shape[:2]) < 64:
            break
        size = (round(image.shape[1] * 0.85), round(image.shape[0] * 0.85))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    out.write_bytes(encoded.tobytes())
    return image.shape[1], image.shape[0]


if __name__ == "__main__":
    main()
