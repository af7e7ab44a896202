"""Check the HOT3D-Clips reader on real data: draw the ground-truth joints over a few frames.

    python -m vidihand.sources.hot3d_check ROOT OUT.png --mano MANO_DIR [--clip clip-001849] [--frames 0,75,149]

Prints the projected wrist of every hand and writes the frames (undistorted, upright pinhole, at the
source's full resolution) side by side with the OpenPose skeletons. If the skeletons sit on the
hands, the camera conversion, the undistortion and the upright turn agree with the data.
"""

from __future__ import annotations

import argparse
import logging
import sys

import cv2
import numpy as np

from vidihand.conventions import HAND_BONES
from vidihand.hands.geometry import project_points

from .base import Intrinsics, Source, SourceError

COLORS = {"left": (60, 120, 255), "right": (255, 60, 60)}  # RGB: left hands blue, right hands red


def draw_hands(frame: np.ndarray, hands, k: Intrinsics) -> np.ndarray:
    """Copy of `frame` [H, W, 3] RGB with each annotation's skeleton drawn on it."""
    out = frame.copy()
    thickness = max(1, frame.shape[0] // 300)
    K = (k.fx, k.fy, k.cx, k.cy)
    for hand in hands:
        uv = project_points(hand.joints3d, K, near="nan")  # NaN behind the camera: those bones are skipped
        for a, b in HAND_BONES:
            if np.all(np.isfinite(uv[[a, b]])):
                cv2.line(
                    out,
                    tuple(int(round(c)) for c in uv[a]),
                    tuple(int(round(c)) for c in uv[b]),
                    COLORS[hand.side],
                    thickness,
                    cv2.LINE_AA,
                )
        if np.all(np.isfinite(uv[0])):
            cv2.circle(out, tuple(int(round(c)) for c in uv[0]), 3 * thickness, (255, 255, 255), -1, cv2.LINE_AA)
    return out


def check_sequence(source: Source, sequence: str | None, frames: list[int], out_path: str) -> int:
    """Draw `frames` of `sequence` (default: the first one with labels) into `out_path`; return an exit code."""
    infos = [i for i in source.sequences() if not i.problem]
    if sequence is not None:
        infos = [i for i in infos if i.sequence == sequence]
    for info in infos:
        hands = source.read_hands(info)
        if hands:
            break
    else:
        print(f"no readable labelled sequence{'' if sequence is None else ' named ' + sequence}", file=sys.stderr)
        return 1
    k = source.intrinsics(info)
    print(
        f"{info.sequence}: {info.num_frames} frames {info.width}x{info.height}, split {info.split}, "
        f"pinhole fx={k.fx:.2f} fy={k.fy:.2f} cx={k.cx:.2f} cy={k.cy:.2f}"
    )
    tiles = []
    for t in [f for f in frames if 0 <= f < info.num_frames]:
        frame = next(iter(source.read_frames(info, t, t + 1)))
        here = [h for h in hands if h.frame == t]
        for hand in here:
            u, v = project_points(hand.joints3d[0], (k.fx, k.fy, k.cx, k.cy), near="nan")
            print(
                f"  frame {t} {hand.side:5s} wrist camera {(np.round(hand.joints3d[0], 3) + 0.0).tolist()} m "
                f"-> pixel ({u:.1f}, {v:.1f})"
            )
        tiles.append(draw_hands(frame, here, k))
    if not tiles:
        print(f"none of the frames {frames} exists in {info.sequence}", file=sys.stderr)
        return 1
    cv2.imwrite(out_path, cv2.cvtColor(np.concatenate(tiles, axis=1), cv2.COLOR_RGB2BGR))
    print(f"wrote {out_path}")
    return 0


def parse_frames(text: str) -> list[int]:
    return [int(t) for t in text.split(",") if t.strip()]


def main(argv: list[str] | None = None) -> int:
    from .hot3d import Hot3dClipsSource

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root"), parser.add_argument("out")
    parser.add_argument("--mano", required=True, help="folder with MANO_RIGHT.pkl and MANO_LEFT.pkl")
    parser.add_argument("--subset", default="train_aria")
    parser.add_argument("--clip", default=None, help="e.g. clip-001849 (default: the first labelled clip)")
    parser.add_argument("--frames", default="0,75,149", type=parse_frames)
    parser.add_argument("--principal-point", default="image_center", choices=("image_center", "calibration"))
    parser.add_argument("--no-upright", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    source = Hot3dClipsSource(
        args.root,
        args.mano,
        subsets=[args.subset],
        principal_point=args.principal_point,
        upright=not args.no_upright,
        clips=None if args.clip is None else [args.clip],
    )
    try:
        return check_sequence(source, None, args.frames, args.out)
    except SourceError as exc:
        print(exc, file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
