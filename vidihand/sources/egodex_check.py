"""Check the EgoDex reader on real data: draw the 21-joint skeletons over a few frames.

    python -m vidihand.sources.egodex_check ROOT OUT.png [--part test] [--task basic_pick_place] [--frames 0,30,60]
        [--camera-axes opencv|arkit]

Prints the camera-frame wrist and its pixel for every hand and writes the frames side by side with
the skeletons. Skeletons upside down or mirrored (or wrists with z <= 0) mean the camera-axes
assumption is wrong for your files: try `--camera-axes arkit` (and then set
`dataset.kwargs.camera_axes=arkit`). EgoDex's own 2D alignment is known to be loose (issue #9 of
its repository), so expect offsets of a few dozen pixels, not a mirror image.
"""

from __future__ import annotations

import argparse
import logging
import sys

from .base import SourceError
from .egodex import CAMERA_AXES, EgoDexSource
from .hot3d_check import check_sequence, parse_frames


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root"), parser.add_argument("out")
    parser.add_argument("--part", default=None, help="part folder, e.g. test (default: every part)")
    parser.add_argument("--task", default=None, help="task folder, e.g. basic_pick_place (default: every task)")
    parser.add_argument("--episode", default=None, help="sequence name PART/TASK/N (default: the first labelled)")
    parser.add_argument("--frames", default="0,30,60", type=parse_frames)
    parser.add_argument("--camera-axes", default="opencv", choices=sorted(CAMERA_AXES))
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    source = EgoDexSource(
        args.root,
        parts=None if args.part is None else [args.part],
        tasks=None if args.task is None else [args.task],
        camera_axes=args.camera_axes,
    )
    try:
        return check_sequence(source, args.episode, args.frames, args.out)
    except SourceError as exc:
        print(exc, file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
