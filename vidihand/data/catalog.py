"""The trainable segments of one tap: the feature index joined with the segment store.

For each segment the loader needs where its features are (feature grid, row), its dataset (for
the sampling weights), its camera (intrinsics of the padded frames, unpadded image size) and
its exact padded frame size and frame count — the segment store's grid `T x H_pad x W_pad`,
not a guess from the patch grid. Only segments whose (segment, tap) completion record exists
are trusted (docs/architecture.md §3); a partial cache is an error unless the caller opts to skip.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cache_schema import artifact as art
from cache_schema import features as feat
from cache_schema import segments as seg
from cache_schema.storage import location

log = logging.getLogger(__name__)
FRAMES_PER_LATENT = 4  # Wan VAE: 4k+1 frames -> k+1 latent frames (docs/conventions.md)


@dataclass
class Catalog:
    """Per trainable segment (sorted by segment id): N entries."""

    segment_ids: list[str]
    datasets: list[str]
    grids: list[str]  # feature grid `{F_lat}x{H_pat}x{W_pat}`
    rows: np.ndarray  # [N] int64, row in the grid's feature array
    intrinsics: np.ndarray  # [N, 4] float32 fx, fy, cx, cy of the padded frames
    image_size: np.ndarray  # [N, 2] float32 unpadded (width, height) px
    num_frames: np.ndarray  # [N] int64 T
    padded_wh: np.ndarray  # [N, 2] int64 (W_pad, H_pad) px

    def __len__(self) -> int:
        return len(self.segment_ids)

    def fingerprint(self) -> str:
        return hashlib.sha256(
            "\n".join(f"{s}|{g}|{r}" for s, g, r in zip(self.segment_ids, self.grids, self.rows)).encode()
        ).hexdigest()[:16]


def _as_list(value: str | Sequence[str] | None) -> list[str] | None:
    return None if value is None else [value] if isinstance(value, str) else list(value)


def check_same_store(features_root: Path, segments_root: Path) -> None:
    """The feature cache records the segment store it was extracted from; refuse another one."""
    fmeta, smeta = art.read_meta(features_root), art.read_meta(segments_root)
    if fmeta is None or smeta is None:
        return
    expected = fmeta.provenance_inputs.get("segments")
    if expected is not None and expected != smeta.provenance:
        raise art.ProvenanceMismatch(
            f"{features_root} was extracted from segment store {str(expected)[:16]}, but {segments_root} has "
            f"provenance {smeta.provenance[:16]}; point segments_root at the store the features came from"
        )


def build_catalog(
    features_root: str | Path,
    segments_root: str | Path,
    tap: str,
    split: str | Sequence[str] | None = None,
    datasets: str | Sequence[str] | None = None,
    skip_incomplete: bool = False,
) -> Catalog:
    features_root, segments_root = location(features_root), location(segments_root)  # a folder or a bucket
    cache = feat.FeatureCache(features_root)
    if not (features_root / feat.INDEX).exists():
        raise FileNotFoundError(f"{features_root / feat.INDEX}: no feature index; run the extract stage first")
    taps = cache.taps()
    if tap not in taps:
        raise ValueError(
            f"{features_root}: tap {tap!r} was not extracted; the cache holds {taps}. "
            f"Extract it (extract.taps=[...,{tap}]) or train on one of those"
        )
    check_same_store(features_root, segments_root)
    store = seg.SegmentStore(segments_root)
    cameras = {r["segment_id"]: r for r in store.cameras().to_pylist()}
    seg_index = store.index()
    splits, wanted = _as_list(split), _as_list(datasets)

    entries, incomplete = [], []
    for r in sorted(cache.index().to_pylist(), key=lambda r: r["segment_id"]):
        sid = r["segment_id"]
        if splits is not None and r["split"] not in splits:
            continue
        cam = cameras.get(sid)
        if cam is None or sid not in seg_index:
            raise ValueError(
                f"{features_root}: segment {sid!r} is in the feature index but not in the segment "
                f"store {segments_root}; the two artifacts do not belong together"
            )
        if wanted is not None and cam["dataset"] not in wanted:
            continue
        record = art.read_done(features_root, feat.item_id(sid, tap))
        if record is None:
            incomplete.append(sid)
            continue
        info = record.get("info", {})
        if info.get("grid", r["grid"]) != r["grid"] or int(info.get("row", r["row"])) != int(r["row"]):
            raise ValueError(
                f"{features_root}: completion record of {sid}|{tap} names grid {info.get('grid')} row "
                f"{info.get('row')}, the index says {r['grid']} row {r['row']}; rebuild the cache"
            )
        entries.append((r, cam, seg_index[sid][0]))
    if incomplete:
        message = (
            f"{features_root}: {len(incomplete)} segment(s) have no complete features for tap {tap!r} "
            f"(first: {incomplete[:3]}); rerun the extract stage to finish them"
        )
        if not skip_incomplete:
            raise ValueError(message + ", or pass skip_incomplete=True to train on the complete ones")
        log.warning("%s; skipping them", message)
    if not entries:
        raise ValueError(
            f"{features_root}: no segment with features for tap {tap!r} in split {splits} and datasets {wanted}"
        )
    return _assemble(entries)


def _assemble(entries: list[tuple[dict, dict, str]]) -> Catalog:
    padded, frames = [], []
    for r, cam, seg_grid in entries:
        t, h_pad, w_pad = seg.parse_grid(seg_grid)
        f_lat, h_pat, w_pat = feat.parse_grid(r["grid"])
        # The decoder assumes both of these; a mismatch means features and frames disagree.
        if t != FRAMES_PER_LATENT * (f_lat - 1) + 1 or t != int(cam["num_frames"]):
            raise ValueError(
                f"segment {r['segment_id']!r}: {t} frames (store grid {seg_grid}, cameras "
                f"{cam['num_frames']}) do not map to {f_lat} latent frames (feature grid {r['grid']})"
            )
        if h_pad % h_pat or w_pad % w_pat or h_pad // h_pat != w_pad // w_pat:
            raise ValueError(
                f"segment {r['segment_id']!r}: padded frame {w_pad}x{h_pad} is not a whole number of "
                f"square patches of the feature grid {w_pat}x{h_pat}"
            )
        padded.append((w_pad, h_pad))
        frames.append(t)
    return Catalog(
        segment_ids=[r["segment_id"] for r, _, _ in entries],
        datasets=[cam["dataset"] for _, cam, _ in entries],
        grids=[r["grid"] for r, _, _ in entries],
        rows=np.array([r["row"] for r, _, _ in entries], dtype=np.int64),
        intrinsics=np.array([[c["fx"], c["fy"], c["cx"], c["cy"]] for _, c, _ in entries], dtype=np.float32),
        image_size=np.array([[c["width"], c["height"]] for _, c, _ in entries], dtype=np.float32),
        num_frames=np.array(frames, dtype=np.int64),
        padded_wh=np.array(padded, dtype=np.int64),
    )
