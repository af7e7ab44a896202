"""From tables to pictures: the ground truth, each method's `hands` table and its evaluation details
turned into qualitative panels (`vidihand.evaluation.qualitative`) and recording segments
(`vidihand.evaluation.recording`), for the `evaluate` stage (several methods against the ground
truth) and for `infer` (one video, our predictions alone).

Frames come from a callable `frames_of(segment) -> [T, H, W, 3] | None` (the unpadded frames), so
this module never knows where they are stored.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from cache_schema.tables import hand_array
from vidihand.conventions import SIDES
from vidihand.evaluation.frame_choice import FrameChoice, choose_frames, frame_counts, spread_frames
from vidihand.evaluation.metrics import EvaluationDetails
from vidihand.evaluation.qualitative import PanelColumn, qualitative_panel
from vidihand.evaluation.recording import FrameErrors, HandRows, RecordingSegment

GROUND_TRUTH = "ground truth"  # the ground truth's column and recording source
OURS = "ViDiHand (ours)"  # infer's column and recording source (evaluate names it evaluate.method_name)
SIDE_LETTER = {"left": "L", "right": "R"}


class HandLookup:
    """A `hands` table's rows by segment and by (segment, frame); vertex arrays are taken only for
    the rows asked for, so a split's whole table never sits in memory as [N, 778, 3] floats."""

    def __init__(self, table: pa.Table, threshold: float = 0.5, ground_truth: bool = False):
        self.table, self.threshold, self.ground_truth = table, float(threshold), ground_truth
        segment = table.column("segment_id").to_pylist()
        frame = np.asarray(table.column("frame").to_numpy(zero_copy_only=False), np.int64)
        self.by_segment: dict[str, list[int]] = {}
        self.by_frame: dict[tuple[str, int], list[int]] = {}
        for i, (s, f) in enumerate(zip(segment, frame.tolist())):
            self.by_segment.setdefault(s, []).append(i)
            self.by_frame.setdefault((s, f), []).append(i)

    def _rows(self, idx: Sequence[int]) -> pa.Table:
        return self.table.take(pa.array(np.asarray(idx, np.int64)))

    def hands(self, segment: str, frame: int) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """[(side, vertices [778, 3], joints [21, 3])] drawn at that frame: every ground-truth row,
        predictions scoring above the threshold (left before right, then row order)."""
        idx = self.by_frame.get((segment, int(frame)), [])
        if not idx:
            return []
        rows = self._rows(idx)
        score = np.asarray(rows.column("score").to_numpy(zero_copy_only=False), np.float64)
        sides = rows.column("side").to_pylist()
        verts, joints = hand_array(rows, "vertices"), hand_array(rows, "joints3d")
        keep = [k for k in range(len(idx)) if self.ground_truth or score[k] > self.threshold]
        keep.sort(key=lambda k: SIDES.index(sides[k]))
        return [(sides[k], verts[k], joints[k]) for k in keep]

    def scores(self, segment: str, frame: int) -> dict[str, float]:
        """{side: the highest score of that side's rows at that frame}."""
        idx = self.by_frame.get((segment, int(frame)), [])
        rows = self._rows(idx) if idx else None
        out: dict[str, float] = {}
        if rows is not None:
            for side, score in zip(rows.column("side").to_pylist(), rows.column("score").to_pylist()):
                out[side] = max(out.get(side, -1.0), float(score))
        return out

    def segment_rows(self, segment: str) -> HandRows:
        """Every row of one segment, for the recording."""
        idx = self.by_segment.get(segment, [])
        rows = self._rows(idx) if idx else None
        if rows is None:
            return HandRows(np.zeros(0, np.int64), [], np.zeros(0), np.zeros((0, 778, 3)), np.zeros((0, 21, 3)))
        return HandRows(
            np.asarray(rows.column("frame").to_numpy(zero_copy_only=False), np.int64),
            rows.column("side").to_pylist(),
            np.asarray(rows.column("score").to_numpy(zero_copy_only=False), np.float64),
            hand_array(rows, "vertices"),
            hand_array(rows, "joints3d"),
            ground_truth=self.ground_truth,
        )


@dataclass
class _FrameStates:
    """One method's per-(segment, frame, side) detection state (`EvaluationDetails.frames`) as arrays."""

    segment: np.ndarray
    frame: np.ndarray
    side: np.ndarray
    on_screen: np.ndarray
    tp: np.ndarray
    fn: np.ndarray
    fp: np.ndarray

    @classmethod
    def of(cls, details: EvaluationDetails) -> _FrameStates:
        f = details.frames

        def col(name, dtype=None):
            return np.asarray(f.column(name).to_numpy(zero_copy_only=False), dtype)

        return cls(
            np.asarray(f.column("segment_id").to_pylist(), dtype=object),
            col("frame", np.int64),
            np.asarray(f.column("side").to_pylist(), dtype=object),
            col("gt_on_screen", bool),
            col("tp", np.int64) > 0,
            col("fn", np.int64) > 0,
            col("fp", np.int64),
        )

    def at(self, segment: str, frame: int) -> dict[str, tuple[bool, bool, bool, int]]:
        """{side: (on screen, tp, fn, fp count)} at one frame."""
        rows = np.flatnonzero((self.segment == segment) & (self.frame == frame))
        return {
            self.side[i]: (bool(self.on_screen[i]), bool(self.tp[i]), bool(self.fn[i]), int(self.fp[i])) for i in rows
        }


def _caption(state: Mapping[str, tuple[bool, bool, bool, int]]) -> tuple[str, tuple[str, ...]]:
    """("L: TP, R: FN, 1 FP", the missed sides) of one method at one frame."""
    cells, missed, fp = [], [], 0
    for side in SIDES:
        on, tp, fn, n_fp = state.get(side, (False, False, False, 0))
        fp += n_fp
        word = "TP" if tp else ("FN" if fn else "-")
        if fn:
            missed.append(side)
        cells.append(f"{SIDE_LETTER[side]}: {word}")
    return ", ".join(cells) + (f", {fp} FP" if fp else ""), tuple(missed)


def _gt_caption(hands) -> str:
    sides = [side for side, _, _ in hands]
    return ", ".join(sides) if sides else "no hand"


def _check_given(given: Sequence[tuple[str, int]], num_frames: Mapping[str, int], what: str) -> None:
    for segment, frame in given:
        if segment not in num_frames:
            known = sorted(num_frames)[:3]
            raise ValueError(f"{what}: segment {segment!r} is not among the scored segments (e.g. {known})")
        if not 0 <= frame < num_frames[segment]:
            raise ValueError(
                f"{what}: frame {frame} of {segment} is outside 0…{num_frames[segment] - 1} of its segment"
            )


def evaluation_choices(
    details: Mapping[str, EvaluationDetails], count: int, given: Sequence[tuple[str, int]] | None = None
) -> list[FrameChoice]:
    """The frames to draw: `given` (checked against the scored segments), else `count` frames by the
    rule of `frame_choice.choose_frames`, ours being the first method of `details`."""
    names = list(details)
    states = {name: _FrameStates.of(details[name]) for name in names}
    ours = states[names[0]]
    others_fn = np.zeros(len(ours.tp), bool)
    for name in names[1:]:
        others_fn |= states[name].fn
    counts = frame_counts(ours.segment.tolist(), ours.frame, ours.tp, others_fn, ours.on_screen)
    if given:
        num_frames = {}
        for s, f in counts:
            num_frames[s] = max(num_frames.get(s, 0), f + 1)
        _check_given(given, num_frames, "evaluate.qualitative.frames")
        return [FrameChoice(s, f, *counts[(s, f)]) for s, f in given]
    return choose_frames(counts, count)


def choice_reason(choice: FrameChoice, compared: bool, given: bool) -> str:
    """Why this frame: the counts of the rule, in words."""
    what = "chosen by evaluate.qualitative.frames; " if given else ""
    text = f"{what}{choice.hands} on-screen hand(s), ours detects {choice.detected}"
    return text + (f", {choice.wins} of them missed by a compared method" if compared else "")


def evaluation_panels(
    ground_truth: pa.Table,
    methods: Mapping[str, pa.Table],
    details: Mapping[str, EvaluationDetails],
    cameras: pa.Table,
    frames_of: Callable[[str], np.ndarray | None],
    faces: Mapping[str, np.ndarray],
    choices: Sequence[FrameChoice],
    reasons: Sequence[str],
    threshold: float = 0.5,
    cell_height: int = 240,
) -> Iterator[np.ndarray]:
    """One panel per chosen frame: the ground-truth column, then every method of `methods` (ours first).

    Args:
        ground_truth: the `hands` table scored against.
        methods: {name: its `hands` table}, in column order.
        details: {name: its `EvaluationDetails`} (the TP/FN/FP states of the captions and empty slots).
        cameras: the `cameras` table of the scored segments.
        frames_of: segment id -> its unpadded frames [T, H, W, 3], or None.
        choices: the frames (`evaluation_choices`); reasons: one line each, for the title.
    """
    cams = {
        row["segment_id"]: row
        for row in cameras.select(["segment_id", "width", "height", "fx", "fy", "cx", "cy"]).to_pylist()
    }
    gt = HandLookup(ground_truth, ground_truth=True)
    lookups = {name: HandLookup(table, threshold) for name, table in methods.items()}
    states = {name: _FrameStates.of(d) for name, d in details.items()}
    cache: dict[str, np.ndarray | None] = {}
    for choice, reason in zip(choices, reasons):
        s, f = choice.segment_id, choice.frame
        cam = cams[s]
        if s not in cache:
            cache.clear()  # one segment's frames in memory at a time
            cache[s] = frames_of(s)
        frames = cache[s]
        gt_hands = gt.hands(s, f)
        columns = [PanelColumn(GROUND_TRUTH, gt_hands, _gt_caption(gt_hands))]
        for name, lookup in lookups.items():
            caption, missed = _caption(states[name].at(s, f))
            columns.append(PanelColumn(name, lookup.hands(s, f), caption, missed))
        K = (cam["fx"], cam["fy"], cam["cx"], cam["cy"])
        frame = None if frames is None else frames[f]
        title = f"{s}  frame {f}: {reason}"
        yield qualitative_panel(frame, K, (cam["width"], cam["height"]), columns, faces, title, 0, cell_height)


def evaluation_recording(
    ground_truth: pa.Table,
    methods: Mapping[str, pa.Table],
    details: Mapping[str, EvaluationDetails],
    cameras: pa.Table,
    frames_of: Callable[[str], np.ndarray | None],
    segments: Sequence[str] | None = None,
) -> Iterator[RecordingSegment]:
    """The recording's segments, in `cameras` order (or `segments`' order): ground truth, every method's
    rows, and the per-frame errors (MPJPE mm, EPE px) of each method's TP hands."""
    gt = HandLookup(ground_truth, ground_truth=True)
    lookups = {name: HandLookup(table) for name, table in methods.items()}
    samples = {name: _tp_samples(d) for name, d in details.items()}
    rows = {r["segment_id"]: r for r in cameras.to_pylist()}
    for s in segments if segments is not None else list(rows):
        cam = rows[s]
        hands = {GROUND_TRUTH: gt.segment_rows(s), **{name: lk.segment_rows(s) for name, lk in lookups.items()}}
        errors = {name: by_segment[s] for name, by_segment in samples.items() if s in by_segment}
        yield RecordingSegment(
            name=s,
            K=(cam["fx"], cam["fy"], cam["cx"], cam["cy"]),
            width=cam["width"],
            height=cam["height"],
            times=np.arange(cam["num_frames"]) / float(cam["fps"] or 30.0),
            frames=lambda s=s: frames_of(s),
            hands=hands,
            errors=errors,
        )


def _tp_samples(details: EvaluationDetails) -> dict[str, FrameErrors]:
    """{segment: the TP samples' MPJPE (mm) and EPE (px) by (frame, side)}."""
    t = details.samples
    status = np.asarray(t.column("status").to_pylist(), dtype=object)
    keep = np.flatnonzero(status == "tp")
    segment = np.asarray(t.column("segment_id").to_pylist(), dtype=object)[keep]
    frame = np.asarray(t.column("frame").to_numpy(zero_copy_only=False), np.int64)[keep]
    side = np.asarray(t.column("side").to_pylist(), dtype=object)[keep]
    values = {
        "mpjpe_mm": np.asarray(t.column("mpjpe").to_numpy(zero_copy_only=False), np.float64)[keep],
        "epe_px": np.asarray(t.column("epe").to_numpy(zero_copy_only=False), np.float64)[keep],
    }
    out = {}
    for s in dict.fromkeys(segment.tolist()):
        m = segment == s
        out[s] = FrameErrors(frame[m], side[m].tolist(), {k: v[m] for k, v in values.items()})
    return out


# --------------------------------------------------------------------------- inference


def video_frames(
    hands: pa.Table, num_frames: int, count: int, given: Sequence[int] | None, threshold: float
) -> list[int]:
    """The frames of a video to draw: `given` (checked), else `spread_frames` over the hands present."""
    if given:
        bad = [f for f in given if not 0 <= int(f) < num_frames]
        if bad:
            raise ValueError(f"infer.qualitative.frames: frame(s) {bad} outside 0…{num_frames - 1} of the video")
        return [int(f) for f in given]
    frame = np.asarray(hands.column("frame").to_numpy(zero_copy_only=False), np.int64)
    score = np.asarray(hands.column("score").to_numpy(zero_copy_only=False), np.float64)
    present = np.bincount(frame[score > threshold], minlength=num_frames)[:num_frames]
    return spread_frames(present, count) if count > 0 else []


def video_panels(
    name: str,
    frames: np.ndarray,
    K,
    hands: pa.Table,
    faces: Mapping[str, np.ndarray],
    chosen: Sequence[int],
    threshold: float = 0.5,
    method: str = "ViDiHand (ours)",
    given: bool = False,
    cell_height: int = 240,
) -> Iterator[np.ndarray]:
    """One panel per chosen frame of an inferred video: our column alone (no ground truth), captioned
    with each side's score."""
    lookup = HandLookup(hands, threshold)
    H, W = frames.shape[1:3]
    why = "chosen by infer.qualitative.frames" if given else "spread over the video, most hands in its stretch"
    for f in chosen:
        scores = lookup.scores(name, f)
        caption = ", ".join(f"{SIDE_LETTER[s]}: {scores[s]:.2f}" for s in SIDES if s in scores) + " (score)"
        columns = [PanelColumn(method, lookup.hands(name, f), caption)]
        title = f"{name}  frame {f}: {why}"
        yield qualitative_panel(frames[f], K, (W, H), columns, faces, title, None, cell_height)


def video_recording(
    name: str, frames: np.ndarray, times: np.ndarray, K, hands: pa.Table, method: str
) -> RecordingSegment:
    """An inferred video as one recording segment: frames at their times, our rows with their scores."""
    H, W = frames.shape[1:3]
    return RecordingSegment(
        name=name,
        K=tuple(float(k) for k in K),
        width=W,
        height=H,
        times=np.asarray(times, np.float64),
        frames=lambda: frames,
        hands={method: HandLookup(hands).segment_rows(name)},
    )
