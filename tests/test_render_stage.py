"""The render stage through the CLI on a small synthetic set: overlays where the hands are,
resume, and skeleton-only targets for joints-only labels."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from helpers import last_run_record, run_cli

from cache_schema import artifact as art
from cache_schema import integrity, tables
from cache_schema.segments import SegmentStore
from vidihand.hands.geometry import project_points

SMALL = [
    "dataset.kwargs.num_sequences=3",
    "dataset.kwargs.frames_per_sequence=9",
    "dataset.kwargs.width=88",
    "dataset.kwargs.height=64",
    "dataset.segment.num_frames=9",
    "dataset.preprocess.height=56",
    "ray.num_cpus=2",
]


def test_overlays_resume_and_joints_only_segments(tmp_path):
    root = tmp_path / "run"
    assert run_cli("run", "stage=decode", f"paths.root={root}", *SMALL).returncode == 0
    store = SegmentStore(root / "segments")
    gt = store.hands()
    ids = sorted(store.index())
    # Make the last segment's labels joints-only (as EgoDex's are): no vertices, no MANO.
    counts = {sid: 0 for sid in ids}
    for sid in gt.column("segment_id").to_pylist():
        counts[sid] += 1
    joints_only = max(ids, key=lambda sid: (counts[sid], sid))
    assert counts[joints_only] > 0
    mask = pc.equal(gt.column("segment_id"), joints_only)
    for name in ("vertices", "global_orient", "hand_pose", "betas"):
        col = gt.column(name).combine_chunks()
        nulled = pa.FixedSizeListArray.from_arrays(
            col.values, col.type.list_size, mask=pc.or_(mask.combine_chunks(), col.is_null())
        )
        gt = gt.set_column(gt.schema.get_field_index(name), name, nulled)
    tables.write_table(gt, root / "segments" / "hands.parquet")
    integrity.record_tables(root / "segments", "python -m pipeline run stage=decode")  # an edit the store vouches for

    result = run_cli("run", "stage=render", f"paths.root={root}", *SMALL)
    assert result.returncode == 0, result.stderr
    targets = root / "targets"
    assert art.read_done(targets, joints_only)["info"]["kinds"] == ["skeleton"]
    mesh_index = set(SegmentStore(targets / "mesh").index())
    assert joints_only not in mesh_index and set(SegmentStore(targets / "skeleton").index()) == set(ids)

    # Where a labelled, on-screen wrist projects, the overlays changed the pixel; the padding stays black.
    cams = {c["segment_id"]: c for c in store.cameras().to_pylist()}
    changed = 0
    for row in gt.filter(
        pc.is_in(gt.column("segment_id"), value_set=pa.array([i for i in ids if i != joints_only]))
    ).to_pylist():
        cam = cams[row["segment_id"]]
        uv = project_points(
            np.asarray(row["joints3d"]).reshape(21, 3)[:1], np.array([cam["fx"], cam["fy"], cam["cx"], cam["cy"]])
        )[0]
        u, v = int(uv[0]), int(uv[1])
        if not (0 <= u < cam["width"] and 0 <= v < cam["height"]) or row["joints3d"][2] < 0.1:
            continue
        grid, r = store.index()[row["segment_id"]]
        frame = store.read_segment(grid, r)[row["frame"]]
        mesh = SegmentStore(targets / "mesh").read_segment(grid, r)[row["frame"]]
        skeleton = SegmentStore(targets / "skeleton").read_segment(grid, r)[row["frame"]]
        changed += int(np.abs(mesh[v, u].astype(int) - frame[v, u]).sum() > 30)
        changed += int(np.abs(skeleton[v, u].astype(int) - frame[v, u]).sum() > 30)
        assert cam["width"] < mesh.shape[1] and cam["height"] < mesh.shape[0]
        assert mesh[:, cam["width"] :].max() == 0 and skeleton[cam["height"] :].max() == 0
    assert changed >= 4

    # Resume: nothing to redo; a removed record redoes only its segment, with the same bytes.
    first = next(i for i in ids if i != joints_only)
    before = SegmentStore(targets / "mesh").read_segment(*store.index()[first]).tobytes()
    assert run_cli("run", "stage=render", f"paths.root={root}", *SMALL).returncode == 0
    assert last_run_record(targets)["ran"] == 0
    art.remove_done(targets, first)
    assert run_cli("run", "stage=render", f"paths.root={root}", *SMALL).returncode == 0
    assert [m["item"] for m in last_run_record(targets)["manifests"]] == [first]
    assert SegmentStore(targets / "mesh").read_segment(*store.index()[first]).tobytes() == before
