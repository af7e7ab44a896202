"""Check the ARCTIC source against your copy of the data, by eye:

    python -m vidihand.sources.arctic_check ROOT MANO_DIR OUT.png [--sequence s01/box_grab_01] [--frames 4]

Draws the ground-truth joints of both hands (left blue, right red), as this source computes them,
projected with its intrinsics into the *undistorted* frames, side by side, and prints the wrist
pixels. If the skeletons sit on the hands, the UNCONFIRMED facts the loader assumes hold for your
copy: dist8 = OpenCV rational order, `ioi_offset` alignment (a mismatch shows as skeletons lagging or
leading a moving hand), world→egocam direction, and the wrist-offset correction.
"""

from __future__ import annotations

import argparse
import logging

import numpy as np

from vidihand.hands.drawing import draw_hands, save_montage
from vidihand.hands.geometry import project_points
from vidihand.sources.arctic import ArcticSource


def preview(root: str, hand_model_path: str, out: str, sequence: str | None = None, frames: int = 4) -> list[str]:
    """Write the overlay montage for one sequence (default: the first usable one); return the
    printed lines (sequence, then per frame and hand the wrist pixel)."""
    subjects = [sequence.split("/")[0]] if sequence else None
    source = ArcticSource(root, hand_model_path, subjects=subjects)
    infos = [i for i in source.sequences() if not i.problem and (sequence is None or i.sequence == sequence)]
    if not infos:
        raise SystemExit(f"no usable ARCTIC sequence {sequence or ''} under {root} (run decode to see why)")
    info = infos[0]
    k = source.intrinsics(info)
    hands = source.read_hands(info)
    picks = np.linspace(0, info.num_frames - 1, max(1, frames)).round().astype(int)
    lines = [
        f"{info.sequence} ({info.split}): {info.num_frames} frames from image "
        f"{info.extra['first_image']:05d}.jpg, ioi_offset {info.extra['ioi_offset']}, annotation rows "
        f"{info.frame_offset}…{info.frame_offset + info.num_frames - 1}, "
        f"K fx={k.fx:.1f} fy={k.fy:.1f} cx={k.cx:.1f} cy={k.cy:.1f}"
    ]
    drawn = []
    for t in picks:
        frame = next(source.read_frames(info, int(t), int(t) + 1))
        mine = [h for h in hands if h.frame == t]
        drawn.append(draw_hands(frame, mine, (k.fx, k.fy, k.cx, k.cy)))
        for h in mine:
            u, v = project_points(h.joints3d[0], (k.fx, k.fy, k.cx, k.cy))
            lines.append(
                f"  frame {t:4d} (image {info.extra['first_image'] + t:05d}.jpg, row {info.frame_offset + t}) "
                f"{h.side:5s} wrist "
                f"({u:7.1f}, {v:7.1f}) px at depth {h.joints3d[0, 2]:.3f} m"
            )
    save_montage(drawn, out)
    lines.append(f"wrote {out}")
    return lines


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", help="ARCTIC data folder (holding raw_seqs/, images/, meta/)")
    parser.add_argument("hand_model_path", help="folder with MANO_RIGHT.pkl and MANO_LEFT.pkl")
    parser.add_argument("out", help="output image, e.g. arctic_check.png")
    parser.add_argument("--sequence", help="e.g. s05/box_use_01 (default: the first usable one)")
    parser.add_argument("--frames", type=int, default=4)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    print("\n".join(preview(args.root, args.hand_model_path, args.out, args.sequence, args.frames)))


if __name__ == "__main__":
    main()
