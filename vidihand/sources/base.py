"""The contract between a dataset reader and the `decode` stage.

A `Source` lists the sequences of one dataset and reads each one: its frames (RGB uint8 at the
original resolution, already undistorted to a pinhole camera), the pinhole intrinsics of those
frames, and — where the dataset has labels — the per-frame hand annotations in the camera frame
(in the project's conventions: meters, OpenCV camera axes, the 21 OpenPose-ordered joints of
`vidihand.conventions`, rotation matrices, flat-hand pose). Resizing, padding and cutting into
segments are the `decode` stage's job, not the source's: 3D annotations do not change under a
resize, only the intrinsics do. The helpers every reader shares live here too: sequence names
(`sanitize_sequence_name`) and the seeded train/test split (`seeded_test_split`).
"""

from __future__ import annotations

import re
from abc import ABC, abstractmethod
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np


class SourceError(Exception):
    """A deterministic problem with one sequence's input files (corrupt, missing, inconsistent).

    The message must name the file and say what is wrong and what to do; the stage records it
    in the artifact's failure report and carries on with the other sequences.
    """


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics (pixels) of the frames a source yields."""

    fx: float
    fy: float
    cx: float
    cy: float

    def scaled(self, sx: float, sy: float) -> Intrinsics:
        # u = fx·x/z + cx with no half-pixel shift: scaling the image by s
        # scales every term of u, so cx scales exactly like fx.
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy)


@dataclass(frozen=True)
class SequenceInfo:
    """What the planner needs to know about a sequence without decoding it."""

    dataset: str
    sequence: str  # sanitised (see `sanitize_sequence_name`); may contain '/' for hierarchy
    split: str  # train / val / test
    num_frames: int  # best estimate before decoding (container metadata for videos)
    width: int  # original frame size, before resize
    height: int
    fps: float
    # Non-empty when the source could not probe this sequence (corrupt file, unsupported
    # extension, too short...): `decode` then reports it as a failed item naming the file,
    # and every other sequence still decodes. The message says what is wrong and what to do.
    problem: str = ""
    # Where frame 0 sits in the dataset's own frame numbering (ARCTIC: its annotation row). Frames
    # are still read and cut into segments from frame 0; `decode` adds this to every segment's
    # `start_frame` (and so to its id), so that `start_frame + frame` is the dataset's frame index.
    frame_offset: int = 0
    extra: dict = field(default_factory=dict, compare=False, hash=False)  # source-private


@dataclass
class HandAnnotation:
    """One annotated hand in one frame (frame index 0-based within the sequence)."""

    frame: int
    side: str  # "left" | "right"
    joints3d: np.ndarray  # [21, 3] camera frame, meters, OpenPose order
    vertices: np.ndarray | None = None  # [778, 3] camera frame (None: joints-only labels)
    global_orient: np.ndarray | None = None  # [3, 3] wrist rotation in the camera frame
    hand_pose: np.ndarray | None = None  # [15, 3, 3] relative to the flat hand
    betas: np.ndarray | None = None  # [10]


class Source(ABC):
    """One dataset's reader. Subclasses must be picklable (they travel to Ray workers)."""

    dataset: str

    @abstractmethod
    def sequences(self) -> list[SequenceInfo]:
        """All sequences, cheaply (probe headers, do not decode)."""

    @abstractmethod
    def intrinsics(self, info: SequenceInfo) -> Intrinsics:
        """Pinhole intrinsics of the frames `read_frames` yields (original resolution)."""

    @abstractmethod
    def read_frames(self, info: SequenceInfo, start: int = 0, stop: int | None = None) -> Iterator[np.ndarray]:
        """Yield frames `start … stop-1` (stop=None: to the end) as `[height, width, 3]` uint8 RGB
        in order; raise `SourceError` on bad input. May yield fewer than asked when the file
        turns out shorter than its header said."""

    def read_hands(self, info: SequenceInfo) -> list[HandAnnotation]:
        """Hand annotations of the sequence (empty for unlabelled video)."""
        return []

    def read_camera_poses(self, info: SequenceInfo) -> np.ndarray | None:
        """The camera-to-world pose of every frame `read_frames` yields, `[num_frames, 4, 4]` float64
        (X_world = T · X_cam, X_cam in the OpenCV frame of the yielded frames, i.e. of the hand
        annotations), NaN where a frame has none; None for a dataset without camera poses. The same
        world-to-camera motion `read_hands` moves the dataset's world-frame labels with, inverted."""
        return None

    @classmethod
    def layout_problems(cls, kwargs: dict) -> list[str]:
        """What is missing from the released layout the source would read with these constructor
        arguments, one line each (empty: it looks right). Cheap: a few `stat`s and directory
        listings, no file is opened, so a run can check every dataset before any stage starts."""
        return []


_UNSAFE = re.compile(r"[^A-Za-z0-9_.\-]+")


def sanitize_sequence_name(name: str) -> str:
    """Make a sequence name safe to embed in a path and a segment id.

    Keeps the dataset's own hierarchy ('/'-separated parts) but removes empty parts, '.' and
    '..' parts, and any character outside [A-Za-z0-9_.-] (replaced by '_').
    """
    parts = []
    for part in name.replace("\\", "/").split("/"):
        part = _UNSAFE.sub("_", part).strip("._") or ""
        if part and part not in (".", ".."):
            parts.append(part)
    if not parts:
        raise ValueError(f"sequence name {name!r} is empty after sanitising")
    return "/".join(parts)


# --------------------------------------------------------------------------- split helpers


def seeded_test_split(groups: Sequence[str], test_fraction: float, seed: int) -> set[str]:
    """round(test_fraction·N) of the N distinct groups, chosen by a seeded permutation of their sorted names."""
    unique = sorted(set(groups))
    count = int(round(test_fraction * len(unique)))
    order = np.random.default_rng(seed).permutation(len(unique))
    return {unique[i] for i in order[:count]}
