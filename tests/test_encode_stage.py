"""The encode stage through the CLI on tiny synthetic clips: latents equal the backbone's own VACE
context and VAE encoding, only training segments are encoded, a crash between data and record is
redone on rerun, and verify catches a corrupted chunk."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import TINY_CLIPS, last_run_record, run_cli

from cache_schema import artifact as art
from cache_schema import latents as lat
from cache_schema.segments import SegmentStore
from pipeline.config import load_config
from pipeline.context import RunContext
from vidihand.backbone import TINY_BACKBONE, build_backbone

SMALL = TINY_CLIPS  # three 5-frame segments at 48x32, one of them test


@pytest.fixture(scope="module")
def encoded(tmp_path_factory):
    """decode + render, then encode killed after one segment's data, then encode again."""
    root = tmp_path_factory.mktemp("encode") / "run"
    args = [f"paths.root={root}", *SMALL]
    for stage in ("decode", "render"):
        done = run_cli("run", f"stage={stage}", *args)
        assert done.returncode == 0, done.stdout + done.stderr[-3000:]
    cams = SegmentStore(root / "segments").cameras().to_pylist()
    train = sorted(c["segment_id"] for c in cams if c["split"] == "train")
    victim = train[0]
    died = run_cli("run", "stage=encode", "ray.max_retries=0", *args, f"+faults.crash_after_data='{victim}'")
    assert died.returncode == 1 and victim in died.stderr
    resumed = run_cli("run", "stage=encode", *args)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr[-3000:]
    return root, args, train, victim, cams


def test_latents_equal_the_backbone_encoding_and_cover_the_training_split(encoded):
    root, _, train, victim, cams = encoded
    assert [m["item"] for m in last_run_record(root / "latents")["manifests"]] == [victim]  # only the lost item
    cache = lat.LatentCache(root / "latents")
    index = {r["segment_id"]: r for r in cache.index().to_pylist()}
    assert sorted(index) == train and len(train) < len(cams)  # test segments are never encoded
    assert all(r["kinds"] == ["skeleton", "mesh"] and r["dataset"] == "synthetic" for r in index.values())
    assert cache.attrs()["dtype"] == "float32"

    backbone = build_backbone(TINY_BACKBONE)
    store = SegmentStore(root / "segments")
    drawn = 0
    for sid in (victim, train[-1]):
        grid, row = store.index()[sid]
        entry = index[sid]
        assert entry["grid"] == "2x4x6" and entry["row"] == row  # 5x32x48 frames -> 2x4x6 latents
        frames = store.read_segment(grid, row)
        # The stored halves rebuild exactly the 96-channel context the backbone builds for extraction.
        expected = backbone.vace_context(frames)[0].numpy()
        got = cache.read_context(entry["grid"], row)
        assert got.shape == (96, 2, 4, 6)
        np.testing.assert_array_equal(got, expected)
        for kind in ("skeleton", "mesh"):
            target = SegmentStore(root / "targets" / kind).read_segment(grid, row)
            drawn += not np.array_equal(target, frames)
            x0 = cache.read(entry["grid"], kind, row)
            np.testing.assert_array_equal(x0, backbone.vace_context(target)[0, 16:32].numpy())
    assert drawn > 0  # the targets really carry overlays (a synthetic clip may show no hand)
    assert (root / "latents" / lat.PROMPT).exists()


def test_verify_catches_a_corrupted_chunk_and_disabled_finetune_needs_no_latents(encoded):
    from stages.encode import EncodeStage

    root, args, train, _, _ = encoded
    cfg = load_config([a for a in args if not a.startswith("ray.")])
    ctx = RunContext(cfg)
    stage = EncodeStage()
    plan = stage.plan(ctx)
    assert stage.status(ctx).state == "complete"
    item = next(i for i in plan.items if i.item_id == train[-1])
    record = art.read_done(plan.root, item.item_id)
    assert stage.verify(plan, item, record)
    chunk = lat.LatentCache(plan.root).chunk_path(item.payload["grid"], "mesh", item.payload["row"])
    original = chunk.read_bytes()
    try:
        blob = bytearray(original)
        blob[len(blob) // 2] ^= 0xFF
        chunk.write_bytes(bytes(blob))
        assert not stage.verify(plan, item, record)
    finally:
        chunk.write_bytes(original)
    inactive = next(i for i in plan.items if i.item_id == lat.inactive_item_id("2x4x6"))
    assert stage.verify(plan, inactive, art.read_done(plan.root, inactive.item_id))

    off = load_config([a for a in args if not a.startswith("ray.")] + ["finetune.enabled=false"])
    assert stage.upstream_for(RunContext(off)) == () and "not needed" in str(stage.status(RunContext(off)))
    from stages.extract import ExtractStage, backbone_config

    assert (
        ExtractStage().upstream_for(RunContext(off)) == ("decode",) and backbone_config(off)["vace_checkpoint"] is None
    )
    assert ExtractStage().upstream_for(ctx) == ("decode", "finetune")
    assert backbone_config(cfg)["vace_checkpoint"] == str(root / "finetune" / "mesh" / "vace.safetensors")
    explicit = load_config([a for a in args if not a.startswith("ray.")] + ["extract.vace_checkpoint=/x/v.safetensors"])
    assert ExtractStage().upstream_for(RunContext(explicit)) == ("decode",)
    assert backbone_config(explicit)["vace_checkpoint"] == "/x/v.safetensors"

    # A phase with nothing to learn from is refused on the driver, with what the cache holds.
    from pipeline.stage import PipelineError
    from stages.finetune import FinetuneStage

    FinetuneStage()._check_data(ctx, "joint")  # the synthetic training segments are enough
    absent = load_config([a for a in args if not a.startswith("ray.")] + ["finetune=paper"])
    with pytest.raises(PipelineError, match=r"0 skeleton segment\(s\) of split 'train' in datasets \['egodex'\]"):
        FinetuneStage()._check_data(RunContext(absent), "joint")


def test_in_memory_targets_are_the_stored_lossless_targets_and_provenance_names_the_path(encoded):
    """encode.targets=render (the default) draws exactly the pixels render stores losslessly, needs
    no render upstream, and its provenance says which path made the latents."""
    from stages.common import hand_model_folder, segment_overlays
    from stages.encode import EncodeStage

    root, args, train, _, _ = encoded
    plain = [a for a in args if not a.startswith("ray.")]
    cfg = load_config(plain)
    store = SegmentStore(root / "segments")
    compared = 0
    for sid in train:
        grid, row = store.index()[sid]
        drawn = segment_overlays(store, sid, grid, row, ["skeleton", "mesh"], str(hand_model_folder(cfg)), 0.6)
        assert sorted(drawn) == sorted(art.read_done(root / "targets", sid)["info"]["kinds"])
        for kind, frames in drawn.items():
            np.testing.assert_array_equal(frames, SegmentStore(root / "targets" / kind).read_segment(grid, row))
            compared += 1
    assert compared == 2 * len(train)
    meta = art.read_meta(root / "latents")
    assert meta.provenance_inputs["targets"]["path"] == "render"
    assert meta.extra["targets"] == "render"

    stored = load_config(plain + ["encode.targets=store"])
    stage = EncodeStage()
    assert stage.upstream_for(RunContext(cfg)) == ("decode",)
    assert stage.upstream_for(RunContext(stored)) == ("decode", "render")
    plan = stage.plan(RunContext(stored))
    assert plan.provenance_inputs["targets"] == art.read_meta(root / "targets").provenance
    assert art.stable_hash(plan.provenance_inputs) != meta.provenance  # another path: another cache


def test_shards_of_k_segments_give_the_same_latents_and_a_kill_redoes_only_its_shard(encoded, tmp_path):
    """decode.shard_segments=2: encode items are shards of the segment store's rows, one zarr write
    per array; a worker killed inside one is redone alone and every segment's latents equal the
    one-shard-per-segment cache's."""
    single_root, args, train, _, _ = encoded
    root = tmp_path / "run"
    k2 = [f"paths.root={root}", *SMALL, "decode.shard_segments=2"]
    assert run_cli("run", "stage=decode", *k2).returncode == 0
    plan_items = [a for a in k2 if not a.startswith("ray.")]
    from stages.encode import EncodeStage

    items = [i.item_id for i in EncodeStage().plan(RunContext(load_config(plan_items))).items]
    shards = [i for i in items if i.startswith("shard:")]
    assert shards and all(i.startswith("shard:2x4x6:") for i in shards)
    victim = shards[-1]
    died = run_cli("run", "stage=encode", "ray.max_retries=0", *k2, f"+faults.crash_after_data='{victim}'")
    assert died.returncode == 1 and victim in died.stderr
    assert run_cli("run", "stage=encode", *k2).returncode == 0
    record = last_run_record(root / "latents")
    assert victim in [m["item"] for m in record["manifests"]] and record["skipped"] >= 1

    one, batched = lat.LatentCache(single_root / "latents"), lat.LatentCache(root / "latents")
    rows_one = {r["segment_id"]: r for r in one.index().to_pylist()}
    rows_k = {r["segment_id"]: r for r in batched.index().to_pylist()}
    assert sorted(rows_k) == sorted(rows_one) == train
    for sid in train:
        assert rows_k[sid]["kinds"] == rows_one[sid]["kinds"]
        for name in ("control", *rows_k[sid]["kinds"]):
            np.testing.assert_array_equal(
                batched.read(rows_k[sid]["grid"], name, rows_k[sid]["row"]),
                one.read(rows_one[sid]["grid"], name, rows_one[sid]["row"]),
            )
    control = root / "latents" / lat.LATENTS / "2x4x6" / "control"
    files = [p for p in control.rglob("*") if p.is_file() and p.name != "zarr.json"]
    assert len(files) == len(shards)  # one file per shard, not one per segment
