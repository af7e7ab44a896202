"""Check the HOI4D source against your copy of the data:

    python -m vidihand.sources.hoi4d_check ROOT MANO_DIR OUT.png [--sequence ZY.../H1/C1/N01/S1/s01/T1] [--frames 4]

Draws the ground-truth joints (left blue, right red) as this source computes them, projected with
`camera_params/<camera>/intrin.npy`, over a few video frames, and compares them with the 2D
keypoints HOI4D stores in each pickle (`kps2D`, pixels of the 1920x1080 frame). A mean distance
of a few pixels confirms at once the UNCONFIRMED facts the loader assumes: the intrinsics, pickle
`<t>` = video frame t, the wrist at J0(β) + trans, and our fingertip vertices. The distance is
printed for two readings of the `kps2D` joint order (OpenPose/manopth, and MANO's kinematic order
with the tips last); the smaller one tells which order the file uses.
"""

from __future__ import annotations

import argparse
import logging

import numpy as np

from vidihand.conventions import MANO_TO_OPENPOSE
from vidihand.hands.drawing import draw_hands, save_montage
from vidihand.hands.geometry import project_points
from vidihand.sources.files import load_pickle
from vidihand.sources.hoi4d import HOI4DSource, pickle_frames

# kps2D read as MANO order (16 kinematic joints + tips thumb, index, middle, ring, pinky) → OpenPose:
# the permutation our hand model applies; a list, so that it indexes rows.
MANO21_TO_OPENPOSE = list(MANO_TO_OPENPOSE)


def preview(root: str, hand_model_path: str, out: str, sequence: str | None = None, frames: int = 4) -> list[str]:
    source = HOI4DSource(root, hand_model_path)
    if sequence:
        infos = [source._probe(sequence)]
    else:
        infos = source.sequences()
    infos = [i for i in infos if not i.problem]
    if not infos:
        raise SystemExit(f"no usable HOI4D sequence {sequence or ''} under {root} (run decode to see why)")
    info = infos[0]
    k = source.intrinsics(info)
    hands = source.read_hands(info)
    annotated = sorted({h.frame for h in hands})
    picks = [annotated[int(i)] for i in np.linspace(0, len(annotated) - 1, max(1, frames)).round()]
    lines = [
        f"{info.extra['name']}: {info.num_frames} frames {info.width}x{info.height} @ {info.fps:g} fps, "
        f"K fx={k.fx:.1f} fy={k.fy:.1f} cx={k.cx:.1f} cy={k.cy:.1f}"
    ]
    drawn, dist = [], {"openpose": [], "mano": []}
    for t in picks:
        frame = next(source.read_frames(info, t, t + 1))
        mine = [h for h in hands if h.frame == t]
        drawn.append(draw_hands(frame, mine, (k.fx, k.fy, k.cx, k.cy)))
        for h in mine:
            uv = project_points(h.joints3d, (k.fx, k.fy, k.cx, k.cy))
            stored = load_pickle(pickle_frames(source._pose_dir(h.side) / info.extra["name"])[t]).get("kps2D")
            line = (
                f"  frame {t:4d} {h.side:5s} wrist ({uv[0, 0]:7.1f}, {uv[0, 1]:7.1f}) px, "
                f"depth {h.joints3d[0, 2]:.3f} m"
            )
            if stored is not None and np.asarray(stored).shape == (21, 2):
                stored = np.asarray(stored, np.float64)
                for order, kp in (("openpose", stored), ("mano", stored[MANO21_TO_OPENPOSE])):
                    dist[order].append(np.linalg.norm(kp - uv, axis=1).mean())
                line += (
                    f"; kps2D mean distance {dist['openpose'][-1]:.1f} px (as OpenPose order), "
                    f"{dist['mano'][-1]:.1f} px (as MANO order)"
                )
            lines.append(line)
    if dist["openpose"]:
        lines.append(
            f"kps2D vs our projection, mean over frames: {np.mean(dist['openpose']):.1f} px read as "
            f"OpenPose order, {np.mean(dist['mano']):.1f} px read as MANO order"
        )
    save_montage(drawn, out)
    lines.append(f"wrote {out}")
    return lines


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("root", help="HOI4D folder (holding HOI4D_release/, handpose/, camera_params/)")
    parser.add_argument("hand_model_path", help="folder with MANO_RIGHT.pkl and MANO_LEFT.pkl")
    parser.add_argument("out", help="output image, e.g. hoi4d_check.png")
    parser.add_argument("--sequence", help="e.g. ZY20210800001/H1/C1/N19/S100/s02/T1 (default: the first usable)")
    parser.add_argument("--frames", type=int, default=4)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    print("\n".join(preview(args.root, args.hand_model_path, args.out, args.sequence, args.frames)))


if __name__ == "__main__":
    main()
