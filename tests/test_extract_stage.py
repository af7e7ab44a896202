"""The extract stage through the CLI on the tiny backbone: cache contents, resume after a crash,
adding taps, provenance of the fine-tune checkpoint, and validate catching a corrupted shard."""

from __future__ import annotations

import os
import re
import shutil

import numpy as np
import pytest
from helpers import last_run_record, rot_bits, run_cli, write_tuned_vace

from cache_schema import artifact as art
from cache_schema import features as feat
from cache_schema.integrity import MissingShard
from cache_schema.segments import SegmentStore
from cache_schema.sharding import read_index
from vidihand.backbone import TINY_BACKBONE, build_backbone, prompt_embeddings
from vidihand.sources.clips import write_clip

STEPS = "extract.sampler.num_steps=4"


def common(root, clips):
    return [
        "dataset=video",
        f"dataset.kwargs.inputs=[{clips}]",
        "dataset.segment.num_frames=5",
        "dataset.preprocess.height=32",
        f"paths.root={root}",
        "ray.num_cpus=2",
        STEPS,
        "finetune.enabled=false",
    ]


@pytest.fixture(scope="module")
def decoded(tmp_path_factory):
    base = tmp_path_factory.mktemp("extract")
    clips = base / "clips"
    write_clip(clips / "a.mp4", 10, 64, 48, seed=1)
    write_clip(clips / "b.mp4", 5, 48, 48, seed=2)
    root = base / "decoded"
    result = run_cli("run", "stage=decode", *common(root, clips))
    assert result.returncode == 0, result.stderr
    return base, clips, root


def fresh_copy(decoded, name):
    base, clips, root = decoded
    target = base / name
    shutil.copytree(root, target)
    return target, clips


def cache_bytes(root):
    cache = feat.FeatureCache(root / "features")
    return {
        (r["segment_id"], tap): cache.read(r["grid"], tap, r["row"]).tobytes()
        for r in cache.index().to_pylist()
        for tap in cache.taps()
    }


def test_features_match_the_library_and_resume_after_a_crash(decoded):
    clean, clips = fresh_copy(decoded, "clean")
    taps = "extract.taps=[L3_s1,L15_s3]"
    assert run_cli("run", "stage=extract", taps, *common(clean, clips)).returncode == 0
    cache = feat.FeatureCache(clean / "features")
    index = {r["segment_id"]: r for r in cache.index().to_pylist()}
    assert sorted(index) == ["video/a/000000", "video/a/000005", "video/b/000000"]
    assert (
        index["video/a/000000"]["grid"] == "2x2x3"
    )  # 64x48 -> 43x32, padded 48x32 and index["video/b/000000"]["grid"] == "2x2x2"
    assert cache.attrs()["dtype"] == "float16" and cache.taps() == ["L15_s3", "L3_s1"]

    # The cache holds exactly what the library computes for that segment (fp16-rounded).
    backbone = build_backbone(TINY_BACKBONE)
    store = SegmentStore(clean / "segments")
    frames = store.read_segment(*store.index()["video/a/000005"])
    expected = backbone.extract_segment(
        frames, "video/a/000005", prompt_embeddings(TINY_BACKBONE, backbone), ["L15_s3"], sampler={"num_steps": 4}
    )["L15_s3"]
    got = cache.read("2x2x3", "L15_s3", index["video/a/000005"]["row"])
    assert got.shape == (32, 2, 2, 3)
    np.testing.assert_array_equal(got, expected.numpy().astype(np.float16))

    # A worker killed after writing a segment's shards, before its records: redone on rerun.
    crashed, _ = fresh_copy(decoded, "crashed")
    died = run_cli(
        "run",
        "stage=extract",
        taps,
        "ray.max_retries=0",
        *common(crashed, clips),
        "+faults.crash_after_data='video/a/000005'",
    )
    assert died.returncode == 1 and "video/a/000000+1" in died.stderr
    resumed = run_cli("run", "stage=extract", taps, *common(crashed, clips))
    assert resumed.returncode == 0, resumed.stderr
    # One payload per shard here (extract.shard_segments=8 > 2 rows per grid): the one in flight — a/000000 and
    # a/000005, both taps, one record — is redone; b's payload is not.
    assert [m["item"] for m in last_run_record(crashed / "features")["manifests"]] == ["video/a/000000+1"]
    assert cache_bytes(crashed) == cache_bytes(clean)
    records = sorted(p.name for p in (crashed / "features" / "done").glob("*.json"))
    assert len(records) == 2  # one record file per payload, not one per (segment, tap)

    # Adding a tap computes only the new (segment, tap) pairs, and says so.
    more = run_cli("run", "stage=extract", "extract.taps=[L3_s1,L15_s3,L29_s2]", *common(clean, clips))
    assert more.returncode == 0, more.stderr
    assert "adding tap(s) ['L29_s2']" in more.stdout + more.stderr
    record = last_run_record(clean / "features")
    assert record["skipped"] == 6 and record["ran"] == 3
    assert sorted(m["taps"] == ["L29_s2"] for m in record["manifests"]) == [True] * 2


def test_other_checkpoint_refused_and_validate_catches_corruption(decoded, tmp_path):
    root, clips = fresh_copy(decoded, "validate")
    assert run_cli("run", "stage=extract", "extract.taps=[L15_s3]", *common(root, clips)).returncode == 0

    # A cache made without the fine-tuned VACE branch is refused for a run that applies one.
    ckpt = write_tuned_vace(tmp_path / "vace.safetensors")
    refused = run_cli(
        "run", "stage=extract", "extract.taps=[L15_s3]", f"extract.vace_checkpoint={ckpt}", *common(root, clips)
    )
    assert refused.returncode == 2
    assert "vace_checkpoint_sha256: null ->" in refused.stderr and "force=true" in refused.stderr

    # Flip a byte of one segment inside a batched shard (a/000000 and a/000005 share one file):
    # validate names that segment alone; a rerun recomputes it alone and keeps its neighbour's
    # bytes, recorded again under the new file's stamp.
    cache = feat.FeatureCache(root / "features")
    rows = {r["segment_id"]: r for r in cache.index().to_pylist()}
    grid, row = rows["video/a/000005"]["grid"], rows["video/a/000005"]["row"]
    shard = cache.shard_path(grid, "L15_s3", row)
    assert shard == cache.shard_path(grid, "L15_s3", rows["video/a/000000"]["row"])
    before = cache_bytes(root)
    layout = cache.layout(grid, "L15_s3")
    with open(shard, "rb") as f:
        offset = int(read_index(f.fileno(), layout, str(shard))[layout.entries_of(row).start][0])
    blob = bytearray(shard.read_bytes())
    blob[offset + 5] ^= 0xFF
    shard.write_bytes(bytes(blob))
    check = run_cli("run", "stage=validate", "extract.taps=[L15_s3]", *common(root, clips))
    assert check.returncode == 1
    assert "CORRUPT video/a/000005|L15_s3 — repair: python -m pipeline run stage=extract" in check.stdout
    assert "video/a/000000|L15_s3" not in check.stdout
    assert "decode: 2 of 2 item(s) verified" in check.stdout
    repaired = run_cli("run", "stage=extract", "extract.taps=[L15_s3]", *common(root, clips))
    assert repaired.returncode == 0
    assert [m["item"] for m in last_run_record(root / "features")["manifests"]] == ["video/a/000005"]
    assert art.read_done(root / "features", "video/a/000005|L15_s3") is not None
    assert cache_bytes(root) == before
    assert run_cli("run", "stage=validate", "extract.taps=[L15_s3]", *common(root, clips)).returncode == 0
    status = run_cli("status", "extract.taps=[L15_s3]", *common(root, clips))
    assert re.search(r"^extract\s+complete", status.stdout, re.M), status.stdout  # the kept row's new stamp holds

    # A kept neighbour is never laundered: a/000000 rots unseen (mtime kept) while a/000005 must
    # be redone (its record gone); the rewrite copies a/000000 but does not vouch for it again,
    # so validate still names it and the next run repairs it.
    with open(shard, "rb") as f:
        offset = int(
            read_index(f.fileno(), layout, str(shard))[layout.entries_of(rows["video/a/000000"]["row"]).start][0]
        )
    st = shard.stat()
    blob = bytearray(shard.read_bytes())
    blob[offset + 3] ^= 0xFF
    shard.write_bytes(bytes(blob))
    os.utime(shard, ns=(st.st_atime_ns, st.st_mtime_ns))
    art.remove_done(root / "features", "video/a/000005|L15_s3")
    assert run_cli("run", "stage=extract", "extract.taps=[L15_s3]", *common(root, clips)).returncode == 0
    check = run_cli("run", "stage=validate", "extract.taps=[L15_s3]", *common(root, clips))
    assert check.returncode == 1 and "CORRUPT video/a/000000|L15_s3" in check.stdout, check.stdout
    assert run_cli("run", "stage=extract", "extract.taps=[L15_s3]", *common(root, clips)).returncode == 0
    assert cache_bytes(root) == before

    # Damage between runs (issue 13, points 5-6): bit rot in the merged hands table (size and
    # mtime kept), a deleted shard, a truncated one. validate names each; reruns repair them all.
    before = cache_bytes(root)
    rot_bits(root / "segments" / "hands.parquet", 4, seed=1)
    lost = cache.shard_path(rows["video/a/000000"]["grid"], "L15_s3", rows["video/a/000000"]["row"])
    lost.unlink()  # the shard of both a segments
    with pytest.raises(MissingShard, match="is missing.*python -m pipeline run stage=extract"):
        cache.read(rows["video/a/000000"]["grid"], "L15_s3", rows["video/a/000000"]["row"])
    cut = cache.shard_path(rows["video/b/000000"]["grid"], "L15_s3", rows["video/b/000000"]["row"])
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 2])
    check = run_cli("run", "stage=validate", "extract.taps=[L15_s3]", *common(root, clips))
    assert check.returncode == 1
    assert "CORRUPT table hands.parquet: its SHA-256 differs" in check.stdout
    for sid in ("video/a/000000", "video/a/000005", "video/b/000000"):
        assert f"CORRUPT {sid}|L15_s3 — repair: python -m pipeline run stage=extract" in check.stdout
    assert run_cli("run", "stage=decode", *common(root, clips)).returncode == 0
    again = run_cli("run", "stage=extract", "extract.taps=[L15_s3]", *common(root, clips))
    assert again.returncode == 0, again.stderr
    manifests = sorted(m["item"] for m in last_run_record(root / "features")["manifests"])
    assert manifests == ["video/a/000000+1", "video/b/000000"]
    assert cache_bytes(root) == before
    assert run_cli("run", "stage=validate", "extract.taps=[L15_s3]", *common(root, clips)).returncode == 0
