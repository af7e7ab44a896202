"""Which frames get a qualitative panel: the stated default rules, and frames given by the user.

Evaluation (`choose_frames`): the frames with the most on-screen ground-truth hands that ours
detects and some compared method misses, spread over segments. Inference (`spread_frames`): frames
spread over the video, each the one with the most hands in its stretch.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

# The rules in words, as report.md and summary.json state them.
EVALUATION_RULE = (
    "the frames with the most on-screen ground-truth hands that ours detects and some compared method misses, "
    "then the most hands ours detects, then the most on-screen hands; one frame per segment per round, "
    "segments ranked by their best frame (ties: the frame nearest the segment's middle, or farthest from "
    "the frames already taken)"
)
VIDEO_RULE = "the video cut into equal stretches, from each the frame with the most hands above the score threshold"


@dataclass(frozen=True)
class FrameChoice:
    """A chosen frame and the counts that chose it."""

    segment_id: str
    frame: int
    wins: int  # on-screen ground-truth hands ours detects and some compared method misses
    detected: int  # on-screen ground-truth hands ours detects
    hands: int  # on-screen ground-truth hands


def frame_counts(
    segment_ids: Sequence[str], frames: np.ndarray, ours_tp: np.ndarray, others_fn: np.ndarray, on_screen: np.ndarray
) -> dict[tuple[str, int], tuple[int, int, int]]:
    """{(segment, frame): (wins, detected, hands)} from per-(segment, frame, side) flags.

    Args:
        segment_ids: [N] segment of each (frame, side) row.
        frames: [N] frame index within the segment.
        ours_tp: [N] bool, ours detects that ground-truth hand (a TP under docs/evaluation.md §2).
        others_fn: [N] bool, some compared method misses it (an FN); all False without a comparison.
        on_screen: [N] bool, the ground-truth hand is on screen.
    """
    out: dict[tuple[str, int], list[int]] = {}
    for s, f, tp, fn, on in zip(segment_ids, np.asarray(frames).tolist(), ours_tp, others_fn, on_screen):
        c = out.setdefault((s, int(f)), [0, 0, 0])
        if on:
            c[0] += int(bool(tp) and bool(fn))
            c[1] += int(bool(tp))
            c[2] += 1
    return {k: tuple(v) for k, v in out.items()}


def choose_frames(counts: Mapping[tuple[str, int], tuple[int, int, int]], count: int) -> list[FrameChoice]:
    """The evaluation's default frames: the rule of docs/evaluation.md ("Qualitative panels").

    Each frame's key is (wins, detected, hands): first the ground-truth hands ours detects and some
    compared method misses, then the hands ours detects, then the on-screen hands. Frames are taken
    in rounds over the segments, so that they spread: each round takes, from every segment, its best
    frame not yet taken (ties: the frame farthest from the segment's frames already taken, and in
    the first round the one nearest the segment's middle, then the earlier), and the segments of a
    round are ranked by that frame's key (ties: segment order). A segment with no on-screen
    ground-truth hand is taken last. The first `count` frames of the rounds are kept.
    """
    by_segment: dict[str, dict[int, tuple[int, int, int]]] = {}
    for (s, f), key in counts.items():
        by_segment.setdefault(s, {})[f] = key
    taken: dict[str, list[int]] = {s: [] for s in by_segment}
    chosen: list[FrameChoice] = []
    while len(chosen) < count:
        round_ = []
        for order, (s, frames) in enumerate(by_segment.items()):
            free = [f for f in frames if f not in taken[s]]
            if not free:
                continue
            middle = (min(frames) + max(frames)) / 2

            def spread(f, s=s, middle=middle):
                return min(abs(f - t) for t in taken[s]) if taken[s] else -abs(f - middle)

            best = max(free, key=lambda f, frames=frames, spread=spread: (frames[f], spread(f), -f))
            round_.append((frames[best], order, s, best))
        if not round_:
            break
        round_.sort(key=lambda r: (tuple(-k for k in r[0]), r[1]))
        for key, _, s, f in round_[: count - len(chosen)]:
            taken[s].append(f)
            chosen.append(FrameChoice(s, f, *key))
    return chosen


def spread_frames(present: np.ndarray, count: int) -> list[int]:
    """Inference's default frames: the video cut into `count` equal parts, from each the frame with the
    most hands above the threshold (ties: nearest the part's middle, then the earlier).

    Args:
        present: [N] hands above the score threshold in each frame.
    """
    n = len(present)
    count = min(count, n)
    out = []
    for k in range(count):
        lo, hi = (k * n) // count, ((k + 1) * n) // count
        middle = (lo + hi - 1) / 2
        out.append(max(range(lo, hi), key=lambda f: (int(present[f]), -abs(f - middle), -f)))
    return out


def parse_frames(values, what: str) -> list[tuple[str, int]]:
    """`SEGMENT:FRAME` strings → [(segment, frame)]; the frame is after the last colon.

    Raises:
        ValueError: naming the value and the expected form.
    """
    out = []
    for value in values or []:
        text = str(value)
        segment, sep, frame = text.rpartition(":")
        if not sep or not segment or not frame.strip().lstrip("-").isdigit():
            raise ValueError(f"{what}: {text!r} is not SEGMENT:FRAME (e.g. arctic/s01_box/000000:40)")
        out.append((segment, int(frame)))
    return out
