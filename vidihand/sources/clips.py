"""Small procedurally generated video clips with sidecar intrinsics.

Used by `make demo` (dataset=demo_video), the decode tests and the decode benchmark: a moving
textured pattern, so that decode and resize have real content to work on.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np


def write_clip(
    path: Path,
    num_frames: int,
    width: int,
    height: int,
    seed: int,
    fps: float = 30.0,
    fourcc: str = "mp4v",
    intrinsics: dict | None = None,
) -> Path:
    """Write one clip (and `<stem>.json` intrinsics unless `intrinsics` is False-y {})."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (height // 8 + 2, width // 8 + 2, 3), dtype=np.uint8)
    texture = cv2.resize(base, (width + 16, height + 16), interpolation=cv2.INTER_NEAREST)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (width, height))
    if not writer.isOpened():
        raise RuntimeError(f"OpenCV cannot write {path} with codec {fourcc}")
    for t in range(num_frames):
        dx, dy = (t * 2) % 16, (t * 3) % 16
        frame = texture[dy : dy + height, dx : dx + width].copy()
        cv2.circle(
            frame,
            (int(width * (0.2 + 0.6 * t / max(num_frames - 1, 1))), height // 2),
            max(4, height // 8),
            (255, 255, 255),
            -1,
        )
        writer.write(frame)
    writer.release()
    if intrinsics is None:
        f = 0.9 * width
        intrinsics = {"fx": f, "fy": f, "cx": width / 2, "cy": height / 2}
    if intrinsics:
        path.with_suffix(".json").write_text(json.dumps(intrinsics))
    return path


def write_demo_clips(
    folder: str | Path, count: int = 3, num_frames: int = 40, width: int = 320, height: int = 240, seed: int = 0
) -> list[Path]:
    folder = Path(folder)
    return [write_clip(folder / f"clip_{i:02d}.mp4", num_frames, width, height, seed + i) for i in range(count)]


if __name__ == "__main__":
    import sys

    out = sys.argv[1] if len(sys.argv) > 1 else "demo_data/clips"
    paths = write_demo_clips(out)
    print(f"wrote {len(paths)} clips to {out}")
