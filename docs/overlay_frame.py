"""The README's picture: one frame of the demo's `overlay.mp4`, beside the input frame.

    make demo-picture          # = make demo, then: python docs/overlay_frame.py
    python docs/overlay_frame.py [--root runs/synthetic] [--out docs/overlay_frame.png]

(It lives in docs/, not benchmarks/: `make bench` runs every script there, and this one needs a
finished demo.)

After `make demo` (which ends by exporting `ROOT/model/{tap}/`), this writes one held-out synthetic
test sequence of the demo's dataset as an H.264 mp4 with its true intrinsics as the sidecar
JSON (what a user's clip and its calibration look like), runs
`python -m pipeline run stage=infer` on it with the demo's bundle, and saves the frame of
`ROOT/infer/{clip}/overlay.mp4` with the most hands above the score threshold, next to the same
input frame, scaled up 2x (nearest neighbour: the demo's frames are 160x128).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parent.parent


def write_mp4(path: Path, frames: list[np.ndarray], fps: float) -> None:
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=round(fps))
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = "yuv420p"
        stream.codec_context.options = {"crf": "12"}
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def decoded_frames(path: Path) -> list[np.ndarray]:
    import av

    with av.open(str(path)) as container:
        return [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", type=Path, default=REPO / "runs" / "synthetic", help="the demo's paths.root")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "overlay_frame.png")
    args = parser.parse_args()
    root = args.root.resolve()
    sys.path.insert(0, str(REPO))
    from cache_schema.layout import BUNDLE_FILE, RunLayout
    from pipeline.config import load_config

    # The demo's bundle: the one of its decoder's tap (conf/decoder/tiny.yaml: the backbone's default tap).
    tap = load_config([f"paths.root={root}"])["decoder"]["tap"]
    bundle = RunLayout(root).model(tap)
    if not (bundle / BUNDLE_FILE).exists():
        sys.exit(f"{bundle / BUNDLE_FILE}: no bundle; run `make demo` first (it ends with stage=export)")

    from vidihand.sources.synthetic import SyntheticSource

    # The demo's dataset (conf/dataset/synthetic.yaml defaults): the held-out sequence with the most hands.
    source = SyntheticSource(root / "hand_model")
    test = [info for info in source.sequences() if info.split == "test"]
    info = max(test, key=lambda i: (len(source.read_hands(i)), -i.extra["index"]))
    clip = root / "demo_clip" / f"{info.sequence}.mp4"
    write_mp4(clip, list(source.read_frames(info)), info.fps)
    k = source.intrinsics(info)
    clip.with_suffix(".json").write_text(json.dumps({"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy}))

    env = dict(os.environ, PYTHONPATH=str(REPO))
    command = [
        sys.executable,
        "-m",
        "pipeline",
        "run",
        "stage=infer",
        f"infer.inputs=[{clip}]",
        f"infer.model={bundle}",
        f"paths.root={root}",
    ]
    print("$", " ".join(command[1:]), flush=True)
    subprocess.run(command, cwd=REPO, env=env, check=True)

    out = root / "infer" / info.sequence
    hands = pq.read_table(out / "hands.parquet")
    threshold = json.loads((out / "summary.json").read_text())["score_threshold"]
    frame = np.asarray(hands.column("frame"))
    shown = np.bincount(frame[np.asarray(hands.column("score")) > threshold], minlength=info.num_frames)
    best = int(np.argmax(shown))
    overlay, original = decoded_frames(out / "overlay.mp4")[best], decoded_frames(clip)[best]
    picture = np.concatenate([original, np.full((original.shape[0], 4, 3), 255, np.uint8), overlay], axis=1)
    picture = cv2.resize(picture, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(
        f"{args.out}: frame {best} of {clip.name} ({shown[best]} hand(s) above {threshold}), "
        f"{args.out.stat().st_size / 1024:.0f} KB"
    )


if __name__ == "__main__":
    main()
