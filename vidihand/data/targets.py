"""Ground-truth hands of the segment store, indexed by segment, turned into `Targets`.

The `hands` table has one row per annotated (segment, frame, side). It is read once (only
the columns the losses use: `vertices` would be ~11x the rest) into float32 arrays sorted by
segment, so a clip's rows are one contiguous slice found by a dict lookup. A loader built
before its worker processes start shares these arrays with them (fork, copy-on-write).

Slots follow docs/conventions.md: slot 0 left, slot 1 right. A hand is `present` where it has a row;
`has_mano` where that row has a wrist rotation, a pose and a shape (joint-only labels such as
EgoDex's have them null). Entries without a label are NaN, which `Targets.finite()` zeroes
before any loss sees them.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch

from cache_schema import segments as seg
from cache_schema import tables
from cache_schema.storage import location
from cache_schema.tables import read_parquet
from vidihand.decoder.losses import Targets

MANO_COLUMNS = ("global_orient", "hand_pose", "betas")
SHAPES = {"joints3d": (tables.NUM_JOINTS, 3), "global_orient": (3, 3), "hand_pose": (15, 3, 3), "betas": (10,)}


def fixed_list_float32(column: pa.ChunkedArray, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """A fixed-size-list column as float32 [N, *shape] (null rows NaN) and its validity [N] bool."""
    col = column.combine_chunks()
    valid = np.asarray(col.is_valid(), dtype=bool) if len(col) else np.zeros(0, bool)
    out = np.full((len(col), int(np.prod(shape))), np.nan, dtype=np.float32)
    if len(col):
        out[valid] = np.asarray(col.flatten(), dtype=np.float32).reshape(-1, out.shape[1])
    return out.reshape((len(col),) + shape), valid


class GroundTruth:
    """Ground-truth hands of a set of segments, O(1) lookup per segment."""

    def __init__(self, hands: pa.Table, where: str = "hands"):
        hands = hands.sort_by([("segment_id", "ascending"), ("frame", "ascending"), ("side", "ascending")])
        sides = np.asarray(hands.column("side").to_pylist(), dtype=object)
        bad = np.flatnonzero(~np.isin(sides, tables.SIDES))
        if len(bad):
            raise ValueError(f"{where}: row {int(bad[0])} has side {sides[bad[0]]!r}; sides are {tables.SIDES}")
        self.slot = (sides == "right").astype(np.int64)  # 0 left, 1 right
        self.frame = np.asarray(hands.column("frame").to_numpy(zero_copy_only=False), dtype=np.int64)
        self.arrays: dict[str, np.ndarray] = {}
        mano_valid = np.ones(hands.num_rows, dtype=bool)
        for name, shape in SHAPES.items():
            self.arrays[name], valid = fixed_list_float32(hands.column(name), shape)
            if name in MANO_COLUMNS:
                mano_valid &= valid
        self.has_mano = mano_valid
        ids = hands.column("segment_id").to_pylist()
        self.where = where
        self.slices: dict[str, tuple[int, int]] = {}
        start = 0
        for i in range(1, len(ids) + 1):
            if i == len(ids) or ids[i] != ids[start]:
                self.slices[ids[start]] = (start, i)
                start = i

    @classmethod
    def load(cls, segments_root: str | Path, segment_ids: Sequence[str] | None = None) -> GroundTruth:
        """Read the store's hands table (restricted to `segment_ids` when given)."""
        path = location(segments_root) / seg.HANDS
        if not path.exists():
            raise FileNotFoundError(
                f"{path}: the segment store has no hands table; run the decode stage "
                "(an unlabelled store still writes an empty one)"
            )
        columns = ["segment_id", "frame", "side", *SHAPES]
        table = read_parquet(path, columns=columns)  # a folder or a bucket
        if segment_ids is not None:
            table = table.filter(
                pc.is_in(table.column("segment_id"), value_set=pa.array(list(segment_ids), pa.string()))
            )
        return cls(table, where=str(path))

    def num_rows(self, segment_id: str) -> int:
        start, stop = self.slices.get(segment_id, (0, 0))
        return stop - start

    def clip_arrays(self, segment_ids: Sequence[str], num_frames: int) -> dict[str, np.ndarray]:
        """Per clip, frame and slot: presence/has_mano [B,T,2] and the label arrays [B,T,2,...] (NaN where absent)."""
        b = len(segment_ids)
        out = {name: np.full((b, num_frames, 2) + shape, np.nan, np.float32) for name, shape in SHAPES.items()}
        out["presence"] = np.zeros((b, num_frames, 2), bool)
        out["has_mano"] = np.zeros((b, num_frames, 2), bool)
        for i, sid in enumerate(segment_ids):
            start, stop = self.slices.get(sid, (0, 0))
            if start == stop:
                continue  # unlabelled clip: no hand anywhere
            frames, slots = self.frame[start:stop], self.slot[start:stop]
            if frames.min() < 0 or frames.max() >= num_frames:
                raise ValueError(
                    f"{self.where}: segment {sid!r} has a hand at frame {int(frames.max())}, "
                    f"outside its {num_frames} frames; the hands table does not match the store"
                )
            if len(set(zip(frames.tolist(), slots.tolist()))) != len(frames):
                raise ValueError(f"{self.where}: segment {sid!r} has duplicate ground-truth rows for one (frame, side)")
            out["presence"][i, frames, slots] = True
            out["has_mano"][i, frames, slots] = self.has_mano[start:stop]
            for name in SHAPES:
                out[name][i, frames, slots] = self.arrays[name][start:stop]
        return out

    def targets(
        self,
        segment_ids: Sequence[str],
        num_frames: int,
        intrinsics: torch.Tensor,
        image_size: torch.Tensor,
        padded_wh: tuple[int, int],
    ) -> Targets:
        """`Targets` of B clips of one grid: intrinsics [B,4], image_size [B,2] unpadded (W, H),
        padded_wh (W_pad, H_pad) of the segment store's frames."""
        a = {k: torch.from_numpy(v) for k, v in self.clip_arrays(segment_ids, num_frames).items()}
        return Targets.from_joints(
            a["joints3d"],
            a["presence"],
            intrinsics,
            image_size,
            padded_wh,
            global_orient=a["global_orient"],
            hand_pose=a["hand_pose"],
            betas=a["betas"],
            has_mano=a["has_mano"],
        )
