"""The decode stage through the real CLI: resume, bad inputs, crash between data and record."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import zarr
from helpers import last_run_record, run_cli

from cache_schema import artifact as art
from cache_schema import integrity
from cache_schema.segments import SegmentStore
from vidihand.sources.clips import write_clip

T = 9  # frames per segment in these tests (4k+1)


def decode_args(root: Path, inputs: list[Path], *extra: str) -> list[str]:
    listed = ",".join(str(p) for p in inputs)
    return [
        "run",
        "stage=decode",
        "dataset=video",
        f"dataset.kwargs.inputs=[{listed}]",
        f"dataset.segment.num_frames={T}",
        "dataset.preprocess.height=64",
        f"paths.root={root}",
        "ray.num_cpus=2",
        *extra,
    ]


@pytest.fixture(scope="module")
def clips(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("clips")
    write_clip(folder / "a.mp4", 2 * T + 3, 96, 72, seed=1)  # 2 segments, tail of 3 dropped
    write_clip(folder / "b.avi", T, 80, 60, seed=2, fourcc="MJPG")  # exactly one segment
    frames = folder / "c_frames"
    frames.mkdir()
    rng = np.random.default_rng(3)
    for i in range(T + 1):
        cv2.imwrite(str(frames / f"{i}.png"), rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    (frames / "intrinsics.json").write_text(json.dumps({"fx": 50, "fy": 50, "cx": 32, "cy": 24}))
    return folder


@pytest.fixture(scope="module")
def decoded(clips, tmp_path_factory) -> Path:
    """One decode of `clips` with the default arguments, shared read-only: the tests that start
    from a decoded root take a copy (`copy_decoded`) instead of decoding again."""
    root = tmp_path_factory.mktemp("decoded") / "run"
    result = run_cli(*decode_args(root, [clips]))
    assert result.returncode == 0, result.stdout + result.stderr
    return root


def copy_decoded(decoded: Path, root: Path) -> Path:
    """A copy of the shared decoded root at `root`, mtimes kept (stamps are size + mtime), as if
    decode had run there: a run tree names its files by relative path."""
    shutil.copytree(decoded, root, symlinks=True, dirs_exist_ok=True)
    return root


def store_bytes(root: Path) -> dict[str, bytes]:
    group = zarr.open_group(root / "segments" / "frames.zarr", mode="r")
    return {name: np.asarray(group[name][:]).tobytes() for name in group.array_keys()}


def test_decode_end_to_end_resume_and_redo_one_item(clips, decoded, tmp_path):
    root = copy_decoded(decoded, tmp_path / "run")
    first = last_run_record(root / "segments")
    assert first["ran"] == 3 and first["skipped"] == 0
    seg_root = root / "segments"
    store = SegmentStore(seg_root)
    cams = store.cameras().to_pylist()
    assert [c["segment_id"] for c in cams] == [
        "video/a/000000",
        "video/a/000009",
        "video/b/000000",
        "video/c_frames/000000",
    ]
    # a.mp4: 96x72 -> height 64, width 85.3 -> 86 (nearest even), padded to 96x64; intrinsics scaled.
    a = cams[0]
    assert (a["width"], a["height"]) == (86, 64)
    assert a["fx"] == pytest.approx(0.9 * 96 * 86 / 96) and a["cy"] == pytest.approx(36 * 64 / 72)
    grid, row = store.index()["video/a/000009"]
    assert grid == f"{T}x64x96"
    segment = store.read_segment(grid, row)
    assert segment.shape == (T, 64, 96, 3) and segment[:, :, 86:].max() == 0  # right padding is black
    assert segment[:, :, :86].mean() > 20
    # The frames folder: frame 0 of the segment is the first PNG, resized 48 -> 64 rows.
    g, r = store.index()["video/c_frames/000000"]
    png = cv2.cvtColor(cv2.imread(str(clips / "c_frames" / "0.png")), cv2.COLOR_BGR2RGB)
    expected = cv2.resize(png, (86, 64), interpolation=cv2.INTER_LINEAR)
    assert np.array_equal(store.read_segment(g, r)[0, :, :86], expected)

    # Second run recomputes nothing.
    second = run_cli(*decode_args(root, [clips]))
    assert second.returncode == 0, second.stderr
    record = last_run_record(seg_root)
    assert record["ran"] == 0 and record["skipped"] == 3

    # Delete one completion record: only that item is redone, bytes unchanged.
    before = store_bytes(root)
    art.remove_done(seg_root, "video/b:000000")
    status = run_cli("status", *decode_args(root, [clips])[2:])
    assert "partial 2 of 3" in status.stdout, status.stdout + status.stderr
    third = run_cli(*decode_args(root, [clips]))
    assert third.returncode == 0, third.stderr
    record = last_run_record(seg_root)
    assert record["ran"] == 1 and [m["item"] for m in record["manifests"]] == ["video/b:000000"]
    assert store_bytes(root) == before
    assert "complete" in run_cli("status", *decode_args(root, [clips])[2:]).stdout


def test_a_copied_tree_is_settled_by_checksum_once_and_nothing_is_redone(clips, decoded, tmp_path):
    """`cp -r` (or `aws s3 sync` back to a disk): the same bytes under new mtimes. Status says the
    records no longer match their files' stamps and which run settles them; that run checks every
    item against its recorded checksum, redoes none, and re-stamps the records, so the next status
    is complete without reading data."""
    root = tmp_path / "copied"
    shutil.copytree(decoded, root, copy_function=shutil.copyfile)  # new mtimes, as `cp -r` gives
    seg_root = root / "segments"
    index = art.completion_index(seg_root)
    rows = index.positions(art.list_done(seg_root))
    assert len(rows) == 3 and not index.stamps_hold(rows).any()
    status = run_cli("status", *decode_args(root, [clips])[2:])
    assert "partial 0 of 3" in status.stdout and "checks them by checksum" in status.stdout, status.stdout
    before = store_bytes(root)

    settled = run_cli(*decode_args(root, [clips]))
    assert settled.returncode == 0, settled.stderr
    record = last_run_record(seg_root)
    assert record["ran"] == 0 and record["skipped"] == 3
    assert store_bytes(root) == before
    index = art.completion_index(seg_root)
    assert index.stamps_hold(index.positions(art.list_done(seg_root))).all()  # re-stamped
    assert "complete" in run_cli("status", *decode_args(root, [clips])[2:]).stdout


def test_crash_between_data_and_record_is_redone_with_equal_bytes(clips, decoded, tmp_path):
    clean, crashed = decoded, tmp_path / "crashed"
    # The item dies (os._exit, like kill -9) after writing its shards, before its record.
    died = run_cli(*decode_args(crashed, [clips], "ray.max_retries=0", "+faults.crash_after_data='video/a:'"))
    assert died.returncode == 1
    assert "video/a:000000" in died.stderr and "worker died" in died.stderr
    assert art.read_done(crashed / "segments", "video/a:000000") is None
    assert art.read_done(crashed / "segments", "video/b:000000") is not None
    resumed = run_cli(*decode_args(crashed, [clips]))
    assert resumed.returncode == 0, resumed.stderr
    assert [m["item"] for m in last_run_record(crashed / "segments")["manifests"]] == ["video/a:000000"]
    assert store_bytes(crashed) == store_bytes(clean)
    for name in ("cameras.parquet", "hands.parquet", "index.parquet"):
        assert (crashed / "segments" / name).read_bytes() == (clean / "segments" / name).read_bytes()


def test_bad_inputs_are_reported_by_file_and_the_rest_completes(tmp_path):
    inputs = tmp_path / "in"
    write_clip(inputs / "good.mp4", T, 64, 48, seed=5)
    (inputs / "garbage.mp4").write_bytes(os.urandom(4096))  # corrupt
    write_clip(tmp_path / "full.avi", 3 * T, 64, 48, seed=6, fourcc="MJPG")
    blob = (tmp_path / "full.avi").read_bytes()
    (inputs / "truncated.avi").write_bytes(blob[: len(blob) // 6])  # truncated
    (inputs / "notes.txt").write_text("not a video")  # unsupported
    zero = cv2.VideoWriter(str(inputs / "zero.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48))
    zero.release()  # zero frames
    write_clip(inputs / "short.mp4", T - 2, 64, 48, seed=7)  # shorter than a segment
    write_clip(inputs / "badk.mp4", T, 64, 48, seed=8, intrinsics={"fx": -3, "fy": 1, "cx": 2, "cy": 2})
    write_clip(inputs / "nok.mp4", T, 64, 48, seed=9, intrinsics={"fx": 40})  # missing keys
    (inputs / "gone.mp4").symlink_to(tmp_path / "deleted.mp4")  # unreadable (dangling link)
    root = tmp_path / "run"
    result = run_cli(*decode_args(root, [inputs]))
    assert result.returncode == 1, result.stdout + result.stderr
    failures = {f["item"].split(":")[0]: f["error"] for f in art.read_failures(root / "segments")}
    expect = {
        "video/garbage": "garbage.mp4: cannot be opened",
        "video/truncated": "truncated.avi",
        "video/notes": "notes.txt: unsupported extension '.txt'",
        "video/zero": "zero.avi",
        "video/short": f"fewer than one segment of {T}",
        "video/badk": "badk.json: focal lengths must be positive",
        "video/nok": "nok.json: missing ['fy', 'cx', 'cy']",
        "video/gone": "gone.mp4: no such file or folder",
    }
    assert set(failures) == set(expect), failures
    for item, text in expect.items():
        assert text in failures[item], (item, failures[item])
        assert item.split("/")[1] in result.stderr
    ids = [
        c["segment_id"] for c in SegmentStore(root / "segments").read_item_tables("video%2Fgood:000000")[0].to_pylist()
    ]
    assert ids == ["video/good/000000"]
    assert run_cli("status", *decode_args(root, [inputs])[2:]).stdout.count("partial 1 of 9") == 1


def test_segment_length_must_be_4k_plus_1(clips, tmp_path):
    result = run_cli(*decode_args(tmp_path, [clips], "dataset.segment.num_frames=10"))
    assert result.returncode == 2
    assert "num_frames=10 is not of the form 4k+1" in result.stderr


def test_provenance_change_is_refused_unless_forced(clips, decoded, tmp_path):
    copy_decoded(decoded, tmp_path)
    other = run_cli(*decode_args(tmp_path, [clips], "dataset.preprocess.height=32"))
    assert other.returncode == 2
    for no in ("force=no", "force=off", "force='false'"):  # each a no, never a yes that deletes
        kept = run_cli(*decode_args(tmp_path, [clips], "dataset.preprocess.height=32", no))
        assert kept.returncode == 2 and "force=true" in kept.stderr, (no, kept.stderr)
    unclear = run_cli(*decode_args(tmp_path, [clips], "dataset.preprocess.height=32", "force=maybe"))
    assert unclear.returncode == 2 and "force='maybe' is not a yes/no value" in unclear.stderr
    meta = art.read_meta(tmp_path / "segments")
    assert f"provenance {meta.provenance[:16]}" in other.stderr and "force=true" in other.stderr
    assert "preprocess.height: 64 -> 32" in other.stderr
    assert (
        "stale provenance"
        in run_cli("status", *decode_args(tmp_path, [clips], "dataset.preprocess.height=32")[2:]).stdout
    )
    forced = run_cli(*decode_args(tmp_path, [clips], "dataset.preprocess.height=32", "force=true"))
    assert forced.returncode == 0, forced.stderr
    assert SegmentStore(tmp_path / "segments").cameras().column("height").to_pylist() == [32] * 4


def test_unknown_stage_lists_known_ones(tmp_path):
    result = run_cli("run", "stage=nope", f"paths.root={tmp_path}")
    assert result.returncode == 2
    assert "unknown stage 'nope'; known stages: all, decode" in result.stderr


def test_cfg_job_prints_the_config_without_running(tmp_path):
    result = run_cli("run", "stage=decode", f"paths.root={tmp_path}", "--cfg", "job")
    assert result.returncode == 0
    assert "stage: decode" in result.stdout and "max_segments_per_item" in result.stdout
    assert not (tmp_path / "segments").exists()


def test_a_composed_dataset_keeps_each_parts_segments_and_grid(clips, tmp_path):
    conf = tmp_path / "conf" / "dataset"
    conf.mkdir(parents=True)
    (conf / "twoparts.yaml").write_text(
        "defaults:\n  - synthetic@parts.synthetic\n  - video@parts.video\n  - _self_\n"
        "name: twoparts\nsource: null\nneeds_hand_model: true\n"
        "sampling_weights: {synthetic: 0.5, video: 0.5}\n"
    )
    root = tmp_path / "run"
    result = run_cli(
        "run",
        "stage=decode",
        "dataset=twoparts",
        f"hydra.searchpath=[file://{tmp_path / 'conf'}]",
        f"dataset.parts.video.kwargs.inputs=[{clips / 'a.mp4'}]",
        "dataset.parts.video.segment.num_frames=9",
        "dataset.parts.video.preprocess.height=64",
        "dataset.parts.synthetic.kwargs.num_sequences=2",
        "dataset.parts.synthetic.kwargs.frames_per_sequence=17",
        f"paths.root={root}",
    )
    assert result.returncode == 0, result.stdout + result.stderr
    store = SegmentStore(root / "segments")
    cams = store.cameras().to_pylist()
    assert sorted({c["dataset"] for c in cams}) == ["synthetic", "video"]
    grids = {c["dataset"]: store.index()[c["segment_id"]][0] for c in cams}
    assert grids == {"synthetic": "17x128x160", "video": f"{T}x64x96"}
    assert store.hands().num_rows > 0  # the synthetic part's labels
    meta = art.read_meta(root / "segments")
    assert sorted(meta.provenance_inputs["parts"]) == ["synthetic", "video"]


def test_status_reports_on_a_fresh_root_and_after_a_decode_only_run(clips, decoded, tmp_path):
    overrides = decode_args(tmp_path, [clips])[2:]
    fresh = run_cli("status", *overrides)
    assert fresh.returncode == 0, fresh.stderr
    assert "decode" in fresh.stdout and "evaluate" in fresh.stdout and "waits for decode (missing)" in fresh.stdout
    copy_decoded(decoded, tmp_path)
    after = run_cli("status", *overrides)
    assert after.returncode == 0, after.stderr
    lines = dict(line.split(None, 1) for line in after.stdout.splitlines() if line.strip())
    assert lines["decode"].startswith("complete") and lines["extract"].startswith("missing — waits for finetune")
    assert lines["evaluate"].startswith("missing")


def test_a_damaged_artifact_json_is_reported_by_status_and_repaired_by_force(clips, decoded, tmp_path):
    copy_decoded(decoded, tmp_path)
    before = store_bytes(tmp_path)
    (tmp_path / "segments" / art.ARTIFACT_META).write_text("[]")
    status = run_cli("status", *decode_args(tmp_path, [clips])[2:])
    assert status.returncode == 0 and "Traceback" not in status.stderr, status.stderr
    assert "decode" in status.stdout and "damaged" in status.stdout and "force=true" in status.stdout
    plain = run_cli(*decode_args(tmp_path, [clips]))
    assert plain.returncode == 2 and "unreadable artifact metadata" in plain.stderr and "Traceback" not in plain.stderr
    forced = run_cli(*decode_args(tmp_path, [clips], "force=true"))
    assert forced.returncode == 0, forced.stderr
    assert store_bytes(tmp_path) == before


def test_replaced_footage_of_the_same_size_and_length_is_redone(tmp_path):
    inputs = tmp_path / "clips"
    write_clip(inputs / "v.mp4", T, 96, 72, seed=1)
    write_clip(inputs / "w.mp4", T, 96, 72, seed=2)
    assert run_cli(*decode_args(tmp_path, [inputs])).returncode == 0
    before = store_bytes(tmp_path)
    write_clip(inputs / "v.mp4", T, 96, 72, seed=3)  # other footage, same size, length and name
    status = run_cli("status", *decode_args(tmp_path, [inputs])[2:])
    assert status.returncode == 0 and "decode         partial 1 of 2" in status.stdout, status.stdout
    again = run_cli(*decode_args(tmp_path, [inputs]))
    assert again.returncode == 0, again.stderr
    record = last_run_record(tmp_path / "segments")
    assert (record["ran"], record["skipped"]) == (1, 1)
    assert store_bytes(tmp_path) != before
    assert last_run_record(tmp_path / "segments") == record
    assert run_cli(*decode_args(tmp_path, [inputs])).returncode == 0
    assert last_run_record(tmp_path / "segments")["ran"] == 0


def segments_by_id(root: Path) -> dict[str, bytes]:
    store = SegmentStore(root / "segments")
    return {sid: store.read_segment(grid, row).tobytes() for sid, (grid, row) in store.index().items()}


def test_batched_shards_read_back_equal_and_a_kill_inside_one_redoes_only_it(clips, decoded, tmp_path):
    """decode.shard_segments=2: a.mp4's 2 segments are one item and one shard file; b.avi and
    c_frames (one segment each) are grouped into another. A worker killed inside the second item loses only
    it; the rerun gives the bytes of an uninterrupted run, and of the one-shard-per-segment layout."""
    single, batched = copy_decoded(decoded, tmp_path / "single"), tmp_path / "batched"
    k2 = ["decode.shard_segments=2"]
    died = run_cli(*decode_args(batched, [clips], *k2, "ray.max_retries=0", "+faults.crash_after_data='video/b:'"))
    assert died.returncode == 1 and "video/b:000000..c_frames" in died.stderr, died.stderr
    assert art.read_done(batched / "segments", "video/a:000000") is not None
    resumed = run_cli(*decode_args(batched, [clips], *k2))
    assert resumed.returncode == 0, resumed.stderr
    assert [m["item"] for m in last_run_record(batched / "segments")["manifests"]] == ["video/b:000000..c_frames"]

    assert segments_by_id(batched) == segments_by_id(single)  # every segment reads back the same
    for name in ("cameras.parquet", "hands.parquet"):
        assert (batched / "segments" / name).read_bytes() == (single / "segments" / name).read_bytes()
    index = SegmentStore(batched / "segments").index()
    assert index["video/a/000000"][1] == 0 and index["video/a/000009"][1] == 1  # shard 0 of its grid

    # Files: one shard per segment before, one per item now (all three inputs share the 9x64x96 grid).
    def shard_files(root: Path) -> list[Path]:
        return [p for p in (root / "segments" / "frames.zarr").rglob("*") if p.is_file() and p.name != "zarr.json"]

    assert len(shard_files(single)) == 4 and len(shard_files(batched)) == 2

    # A store in the old layout (one shard per segment) is still read as it is; asked for another
    # layout it is refused with the command that rebuilds it.
    assert "complete" in run_cli("status", *decode_args(single, [clips])[2:]).stdout
    other = run_cli(*decode_args(single, [clips], *k2))
    assert other.returncode == 2 and "shard_segments: null -> 2" in other.stderr and "force=true" in other.stderr


def test_a_full_input_hash_sees_a_change_the_bounded_sample_misses(tmp_path):
    """decode.input_hash=full: footage changed outside the sampled 3 MiB (same size, same mtime) is
    still told apart; the default sample cannot see it, and the two modes never compare equal."""
    from stages.decode import input_identity

    data = bytearray(np.random.default_rng(0).integers(0, 256, 8 << 20, dtype=np.uint8).tobytes())
    a, b = tmp_path / "a.mp4", tmp_path / "b" / "a.mp4"
    b.parent.mkdir()
    a.write_bytes(bytes(data))
    data[2 << 20] ^= 0xFF  # between the start and the middle sample
    b.write_bytes(bytes(data))
    for path in (a, b):
        os.utime(path, ns=(1_700_000_000_000_000_000, 1_700_000_000_000_000_000))
    assert input_identity(str(a)) == input_identity(str(b))
    assert input_identity(str(a), full=True) != input_identity(str(b), full=True)
    assert input_identity(str(a), full=True) != input_identity(str(a))


def test_a_lost_and_a_truncated_frame_shard_are_named_by_validate_and_repaired_by_a_rerun(clips, decoded, tmp_path):
    """Issue 13, points 5-6, for the segment store: no zeros for a lost shard, no rerun stuck on
    a truncated one."""
    copy_decoded(decoded, tmp_path)
    before = store_bytes(tmp_path)
    store = SegmentStore(tmp_path / "segments")
    index = store.index()
    grid, row = index["video/a/000000"]
    shard = lambda sid: integrity.shard_file(  # noqa: E731
        tmp_path / "segments" / "frames.zarr" / index[sid][0],
        zarr.open_array(tmp_path / "segments" / "frames.zarr" / index[sid][0], mode="r"),
        index[sid][1],
    )
    shard("video/a/000000").unlink()
    cut = shard("video/b/000000")
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 2])
    with pytest.raises(integrity.MissingShard, match="missing.*stage=decode"):
        store.read_segment(grid, row)
    check = run_cli(*decode_args(tmp_path, [clips])[:1], "stage=validate", *decode_args(tmp_path, [clips])[2:])
    assert check.returncode == 1, check.stdout + check.stderr
    assert "CORRUPT video/a:000000" in check.stdout and "CORRUPT video/b:000000" in check.stdout, check.stdout
    again = run_cli(*decode_args(tmp_path, [clips]))
    assert again.returncode == 0, again.stderr
    assert sorted(m["item"] for m in last_run_record(tmp_path / "segments")["manifests"]) == [
        "video/a:000000",
        "video/b:000000",
    ]
    assert store_bytes(tmp_path) == before


def test_a_bad_sequence_in_a_grouped_item_fails_alone_and_a_rerun_redoes_its_shard(tmp_path):
    """decode.shard_segments=2 groups two one-segment clips into one item and shard; the second is cut
    short. The first is decoded and kept, the failure names the second, status says partial,
    and once the file is fixed a rerun redoes the shard whole."""
    inputs = tmp_path / "clips"
    write_clip(inputs / "a.mp4", T, 96, 72, seed=1)
    frames = inputs / "b_frames"
    frames.mkdir()
    rng = np.random.default_rng(3)
    for i in range(T):
        cv2.imwrite(str(frames / f"{i}.png"), rng.integers(0, 255, (72, 96, 3), dtype=np.uint8))
    (frames / "intrinsics.json").write_text(json.dumps({"fx": 80, "fy": 80, "cx": 48, "cy": 36}))
    good = (frames / "5.png").read_bytes()
    (frames / "5.png").write_bytes(good[:200])  # the folder plans fine; frame 5 fails to decode
    args = decode_args(tmp_path, [inputs], "decode.shard_segments=2")
    first = run_cli(*args)
    assert first.returncode == 1, first.stderr
    assert "1 of 2 sequence(s) of this shard failed" in first.stderr and "5.png" in first.stderr, first.stderr
    assert sorted(SegmentStore(tmp_path / "segments").index()) == ["video/a/000000"]
    status = run_cli("status", *args[2:])
    assert "decode         partial 0 of 1" in status.stdout, status.stdout
    (frames / "5.png").write_bytes(good)
    again = run_cli(*args)
    assert again.returncode == 0, again.stderr
    assert sorted(SegmentStore(tmp_path / "segments").index()) == ["video/a/000000", "video/b_frames/000000"]
