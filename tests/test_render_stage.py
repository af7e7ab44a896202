"""The render stage through the CLI on a small synthetic set: overlays where the hands are,
resume, and skeleton-only targets for joints-only labels."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from helpers import last_run_record, reduced_demo, run_cli

from cache_schema import artifact as art
from cache_schema import integrity, tables
from cache_schema.segments import SegmentStore
from vidihand.hands.geometry import project_points

# Three sequences of one 9-frame segment at 88x64, preprocessed to 56 high (a resize, not only a pad).
SMALL = reduced_demo(
    "dataset.kwargs.num_sequences=3",
    "dataset.kwargs.frames_per_sequence=9",
    "dataset.kwargs.width=88",
    "dataset.segment.num_frames=9",
    "dataset.preprocess.height=56",
    "ray.num_cpus=2",
)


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


def _flip_inside(shard: Path, entry: int, inner: int) -> None:
    """Flip one byte in the middle of inner chunk `entry` of a zarr v3 shard file (its index of
    `inner` (offset, nbytes) uint64 pairs and a crc32c sits at the end): size kept, bytes rotten."""
    blob = bytearray(shard.read_bytes())
    index = np.frombuffer(bytes(blob[-(16 * inner + 4) : -4]), dtype="<u8").reshape(inner, 2)
    offset, nbytes = (int(v) for v in index[entry])
    blob[offset + nbytes // 2] ^= 0xFF
    shard.write_bytes(bytes(blob))


def test_batched_target_shards_fail_alone_resume_validate_and_refuse_the_old_layout(tmp_path):
    """decode.shard_segments=2 over 6 segments: targets/ writes one shard file per kind and one
    completion record per 2 segments. In one run a segment without a camera row fails alone (its
    shard-mate is recorded) and another shard's worker dies before its record (kill -9); a rerun
    redoes exactly those two shards, and every segment's bytes equal what a one-shard-per-segment
    render draws. validate names the one segment whose bytes were flipped inside a batched shard,
    and a targets store of the old layout (shards of 1) over this store is refused with the
    command that rebuilds it."""
    from cache_schema.layout import TARGET_KINDS
    from stages.common import segment_overlays

    root = tmp_path / "run"
    args = [f"paths.root={root}", *SMALL, "dataset.kwargs.frames_per_sequence=18", "decode.shard_segments=2"]
    assert run_cli("run", "stage=decode", *args).returncode == 0
    store = SegmentStore(root / "segments")
    index = store.index()
    by_row = sorted(index, key=lambda sid: index[sid][1])
    assert len(by_row) == 6 and [index[s][1] for s in by_row] == list(range(6))
    grid = index[by_row[0]][0]
    # Reference: each segment drawn on its own, as a k = 1 render writes it (lossless store).
    expected = {
        sid: segment_overlays(store, sid, *index[sid], TARGET_KINDS, str(root / "hand_model"), 0.6) for sid in by_row
    }

    # Shard 1 (rows 2, 3): row 3 loses its camera row; shard 2 (rows 4, 5): its worker dies before its record.
    cams_path = root / "segments" / "cameras.parquet"
    original = cams_path.read_bytes()
    bad, crashed = by_row[3], by_row[4:]
    cams = store.cameras()
    tables.write_table(cams.filter(pc.not_equal(cams.column("segment_id"), bad)), cams_path)
    integrity.record_tables(root / "segments", "python -m pipeline run stage=decode")
    first = run_cli("run", "stage=render", "ray.max_retries=0", *args, f"+faults.crash_after_data='{crashed[1]}'")
    assert first.returncode == 1, first.stderr
    targets = root / "targets"
    failures = {f["item"]: f["error"] for f in art.read_failures(targets)}
    assert set(failures) == {f"{by_row[2]}+1", f"{crashed[0]}+1"}, failures
    assert "1 of 2 segment(s) of this shard failed" in failures[f"{by_row[2]}+1"]
    assert bad in failures[f"{by_row[2]}+1"] and by_row[2] not in failures[f"{by_row[2]}+1"]
    assert "worker died" in failures[f"{crashed[0]}+1"]
    done = sorted(sid for sid in by_row if art.read_done(targets, sid) is not None)
    assert done == sorted(by_row[:3])
    assert "render         partial 3 of 6" in run_cli("status", *args).stdout

    cams_path.write_bytes(original)
    integrity.record_tables(root / "segments", "python -m pipeline run stage=decode")
    again = run_cli("run", "stage=render", *args)
    assert again.returncode == 0, again.stderr
    record = last_run_record(targets)
    assert sorted(m["item"] for m in record["manifests"]) == [f"{by_row[2]}+1", f"{crashed[0]}+1"]
    assert record["skipped"] == 2 and record["ran"] == 4  # the failed segment's complete shard-mate is re-rendered
    for sid in by_row:
        assert art.read_done(targets, sid)["info"]["kinds"] == list(expected[sid])
        for kind, frames in expected[sid].items():
            assert SegmentStore(targets / kind).read_segment(*index[sid]).tobytes() == frames.tobytes(), (sid, kind)
    # Files: ceil(6 / 2) = 3 shard files per kind and 3 record files (one per shard), not 6 of each.
    for kind in TARGET_KINDS:
        shards = sorted((targets / kind / "frames.zarr" / grid / "c").rglob("*"))
        assert len([p for p in shards if p.is_file()]) == 3, (kind, shards)
        assert sorted(SegmentStore(targets / kind).index()) == sorted(by_row)
    assert len(list((targets / "done").glob("*.json"))) == 3

    # Bit rot inside a batched shard (row 1 of shard 0, its frame 0): validate names that segment only.
    t = next(iter(expected[by_row[0]].values())).shape[0]
    _flip_inside(targets / "mesh" / "frames.zarr" / grid / "c" / "0" / "0" / "0" / "0" / "0", t, 2 * t)
    check = run_cli("run", "stage=validate", *args)
    assert check.returncode == 1, check.stdout + check.stderr
    assert f"CORRUPT {by_row[1]}" in check.stdout and f"CORRUPT {by_row[0]}" not in check.stdout, check.stdout
    assert "render: 5 of 6 item(s) verified, 1 corrupt" in check.stdout, check.stdout

    # A targets store of the old layout (one shard per segment, no shard_segments in its provenance).
    meta = art.read_meta(targets)
    assert meta.provenance_inputs["shard_segments"] == 2 and meta.extra["shard_segments"] == 2
    old_inputs = {k: v for k, v in meta.provenance_inputs.items() if k != "shard_segments"}
    art.write_meta(targets, art.ArtifactMeta(meta.schema, meta.version, art.stable_hash(old_inputs), old_inputs, {}))
    for kind in TARGET_KINDS:
        shutil.rmtree(targets / kind / "frames.zarr")
        SegmentStore(targets / kind).create_arrays(meta.extra["grids"], None, 1)
    refused = run_cli("run", "stage=render", *args)
    assert refused.returncode == 2, refused.stdout + refused.stderr
    assert "holds 1 segment(s) per shard file" in refused.stderr
    assert "python -m pipeline run stage=render force=true" in refused.stderr
    rebuilt = run_cli("run", "stage=render", *args, "force=true")
    assert rebuilt.returncode == 0, rebuilt.stderr
    for sid in by_row:
        for kind, frames in expected[sid].items():
            assert SegmentStore(targets / kind).read_segment(*index[sid]).tobytes() == frames.tobytes(), (sid, kind)


def test_drawn_kinds_reads_the_completion_index_in_one_pass(tmp_path):
    """finalize's kinds per segment come from the completion index's info column (batched and
    one-item records alike): joints-only segments are skeleton-only, items without a record and
    other info keys are ignored, and the result keeps the caller's order."""
    from cache_schema import records
    from cache_schema.targets import drawn_kinds

    ids = [f"synthetic/seq_{i:04d}/000000" for i in range(7)]
    kinds = [["skeleton", "mesh"], ["skeleton"], [], ["skeleton", "mesh"], ["skeleton"], ["mesh"]]
    entries = [records.entry(sid, "c", {"kinds": k, "note": "a\nb"}) for sid, k in zip(ids, kinds)]
    art.write_done_many(tmp_path, entries[:4])
    art.write_done(tmp_path, ids[4], "c", {"kinds": kinds[4]})
    art.write_done(tmp_path, ids[5], "c", {"kinds": kinds[5]})
    got = drawn_kinds(art.completion_index(tmp_path), list(reversed(ids)))  # ids[6] has no record
    assert {kind: arr.to_pylist() for kind, arr in got.items()} == {
        "skeleton": [ids[4], ids[3], ids[1], ids[0]],
        "mesh": [ids[5], ids[3], ids[0]],
    }
    assert drawn_kinds(art.completion_index(tmp_path), [ids[6]]) == {}
