"""The feature-cache loader: grid/dataset grouping, rank x worker sharding, seeded epochs, dataset
weights, mid-epoch resume, the fast shard reader against zarr, and Targets against hand-computed
values on a tiny segment store + feature cache written with the real schema classes."""

from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import torch

from cache_schema import artifact as art
from cache_schema import features as feat
from cache_schema import segments as seg
from cache_schema import tables
from vidihand.data import GridBatchSampler, ShardReader, build_loader
from vidihand.data.catalog import build_catalog

TAP = "L1_s2"
C = 8
T = 9  # 4 (F_lat - 1) + 1
F_LAT = 3
# segment grid (T, H_pad, W_pad) -> feature grid (F_lat, H_pat, W_pat) at 16 px per patch
GRID_A = (seg.grid_name(T, 32, 48), feat.grid_name(F_LAT, 2, 3))
GRID_B = (seg.grid_name(T, 48, 32), feat.grid_name(F_LAT, 3, 2))
# (dataset, grid, count): arctic all on A; hot3d on A and B
LAYOUT = [("arctic", GRID_A, 10), ("hot3d", GRID_A, 4), ("hot3d", GRID_B, 7)]
K_ARCTIC = dict(fx=100.0, fy=120.0, cx=20.0, cy=15.0, width=40, height=30)
K_HOT3D = dict(fx=50.0, fy=50.0, cx=16.0, cy=24.0, width=32, height=40)


def feature_value(segment_index: int, shape) -> np.ndarray:
    """Distinct, reproducible features per segment (float16-exact values)."""
    rng = np.random.default_rng(1000 + segment_index)
    return (rng.integers(-512, 512, size=shape) / 256.0).astype(np.float16)


def mano_hand(seed: int):
    rng = np.random.default_rng(seed)
    joints = rng.uniform(-0.05, 0.05, size=(21, 3)).astype(np.float32) + np.array([0.01, 0.02, 0.5], np.float32)
    orient = np.linalg.qr(rng.normal(size=(3, 3)))[0].astype(np.float32)
    pose = np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(15)]).astype(np.float32)
    betas = rng.normal(size=10).astype(np.float32)
    return joints, orient, pose, betas


def make_store(root: Path, incomplete: int = 0, codec: str = "none") -> dict:
    """Segment store + feature cache under root; returns what was written, for the expectations."""
    seg_root, feat_root = root / "segments", root / "features"
    store, cache = seg.SegmentStore(seg_root), feat.FeatureCache(feat_root)
    cams, seg_index, feat_index, features = [], [], [], {}
    rows = Counter()
    n = 0
    for dataset, (seg_grid, feat_grid), count in LAYOUT:
        k = K_ARCTIC if dataset == "arctic" else K_HOT3D
        for _ in range(count):
            sid = seg.segment_id(dataset, f"seq{n % 3}", n * T)
            split = "val" if n in (3, 15) else "train"
            cams.append(
                dict(
                    segment_id=sid,
                    dataset=dataset,
                    sequence=f"seq{n % 3}",
                    start_frame=n * T,
                    num_frames=T,
                    fps=30.0,
                    split=split,
                    **k,
                )
            )
            seg_index.append(dict(segment_id=sid, grid=seg_grid, row=rows[seg_grid]))
            feat_index.append(dict(segment_id=sid, grid=feat_grid, row=rows[seg_grid], split=split, num_frames=T))
            features[sid] = (feat_grid, rows[seg_grid], n)
            rows[seg_grid] += 1
            n += 1
    first = cams[0]["segment_id"]  # arctic, K_ARCTIC, padded 48 x 32
    j0, o0, p0, b0 = mano_hand(1)
    j1, _, _, _ = mano_hand(2)
    j1[5] = [0.3, 0.0, 0.5]  # u = 100 * 0.6 + 20 = 80 > width 40: off screen (but inside padded 48? no)
    j1[6] = [-0.1, 0.0, 0.005]  # behind the depth floor: off screen
    hands = tables.hands_table(
        segment_id=[first, first],
        frame=[0, 2],
        side=["left", "right"],
        joints3d=[j0, j1],
        vertices=[np.zeros((778, 3), np.float32), None],
        global_orient=[o0, None],
        hand_pose=[p0, None],
        betas=[b0, None],
    )
    store.write_item_tables(
        "all", tables.cameras_table(cams), hands, pa.Table.from_pylist(seg_index, schema=seg.INDEX_SCHEMA)
    )
    store.finalize(["all"])
    grids = Counter()
    for _, (_, fg), count in LAYOUT:
        grids[fg] += count
    cache.create_arrays(dict(grids), [TAP], C, "float16", codec=codec)
    cache.write_index(pa.Table.from_pylist(feat_index, schema=feat.INDEX_SCHEMA))
    for i, (sid, (grid, row, index)) in enumerate(sorted(features.items())):
        f, h, w = feat.parse_grid(grid)
        checksum = cache.write(grid, TAP, row, feature_value(index, (C, f, h, w)))
        if i >= incomplete:
            art.write_done(feat_root, feat.item_id(sid, TAP), checksum, {"grid": grid, "row": row})
    return dict(
        seg_root=seg_root,
        feat_root=feat_root,
        cams={c["segment_id"]: c for c in cams},
        features=features,
        first=first,
        hands=(j0, o0, p0, b0, j1),
    )


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return make_store(tmp_path_factory.mktemp("store"))


def loader(store, **kw):
    kw.setdefault("split", None)
    kw.setdefault("batch_size", 3)
    kw.setdefault("seed", 5)
    return build_loader(store["feat_root"], store["seg_root"], TAP, **kw)


def epoch_ids(ld) -> list[list[str]]:
    return [b.segment_ids for b in ld]


# ------------------------------------------------------------------------------ shards


def test_shard_reader_equals_zarr_read(store, tmp_path):
    cache = feat.FeatureCache(store["feat_root"])
    for sid, (grid, row, index) in store["features"].items():
        reader = ShardReader(cache, grid, TAP)
        assert reader.fast
        c, f, h, w = reader.shape
        out = np.empty((f, c, h, w), np.float16)
        reader.read_into(row, out)
        np.testing.assert_array_equal(out.transpose(1, 0, 2, 3), cache.read(grid, TAP, row))
        np.testing.assert_array_equal(out.transpose(1, 0, 2, 3), feature_value(index, (c, f, h, w)))
    # A codec takes the zarr path; same values.
    z = make_store(tmp_path / "zstd", codec="zstd")
    grid, row, index = next(iter(z["features"].values()))
    reader = ShardReader(feat.FeatureCache(z["feat_root"]), grid, TAP)
    assert not reader.fast
    out = np.empty((F_LAT, C) + feat.parse_grid(grid)[1:], np.float16)
    reader.read_into(row, out)
    np.testing.assert_array_equal(out.transpose(1, 0, 2, 3), feature_value(index, (C,) + feat.parse_grid(grid)))


def test_shard_reader_rejects_damaged_index(store, tmp_path):
    z = make_store(tmp_path / "bad")
    cache = feat.FeatureCache(z["feat_root"])
    grid, row, _ = next(iter(z["features"].values()))
    path = cache.shard_path(grid, TAP, row)
    data = bytearray(path.read_bytes())
    data[-10] ^= 0xFF  # inside the index, before its checksum
    path.write_bytes(bytes(data))
    reader = ShardReader(cache, grid, TAP)
    with pytest.raises(OSError, match="checksum"):
        reader.read_into(row, np.empty((F_LAT, C) + feat.parse_grid(grid)[1:], np.float16))


# ------------------------------------------------------------------------------ grouping, sharding


def test_batches_never_mix_grids_or_datasets(store):
    cams = store["cams"]
    ld = loader(store, drop_last=False)
    seen = 0
    for batch in ld:
        grids = {store["features"][s][0] for s in batch.segment_ids}
        datasets = {cams[s]["dataset"] for s in batch.segment_ids}
        assert len(grids) == 1 and len(datasets) == 1
        assert batch.grid == grids.pop()
        f, h, w = feat.parse_grid(batch.grid)
        assert batch.features.shape == (len(batch), C, f, h, w) and batch.features.dtype == torch.float16
        seen += len(batch)
    assert seen == len(cams)


@pytest.mark.parametrize("world_size,num_workers,worker_type", [(1, 0, "process"), (2, 2, "process"), (3, 2, "thread")])
def test_ranks_and_workers_cover_every_row_once(store, world_size, num_workers, worker_type):
    ids = []
    for rank in range(world_size):
        ld = loader(
            store, drop_last=False, rank=rank, world_size=world_size, num_workers=num_workers, worker_type=worker_type
        )
        got = [s for b in epoch_ids(ld) for s in b]
        assert len(got) == len(set(got))
        ids += got
    assert sorted(ids) == sorted(store["cams"])  # union = every row, each exactly once


def test_worker_batches_equal_in_process_batches(store):
    """Process workers deliver the same batches, in the same order, with the same bytes."""
    a = list(loader(store, world_size=2, rank=1))
    b = list(loader(store, world_size=2, rank=1, num_workers=2, prefetch_factor=1, worker_type="process"))
    assert [x.segment_ids for x in a] == [x.segment_ids for x in b]
    for x, y in zip(a, b):
        assert torch.equal(x.features, y.features)
        assert torch.equal(x.targets.joints2d.nan_to_num(-9), y.targets.joints2d.nan_to_num(-9))


def test_drop_last_gives_full_batches_and_equal_steps_per_rank(store):
    loaders = [loader(store, drop_last=True, rank=r, world_size=3) for r in range(3)]
    lengths = {len(ld) for ld in loaders}
    assert len(lengths) == 1
    per_rank = [epoch_ids(ld) for ld in loaders]
    assert {len(p) for p in per_rank} == lengths
    flat = [s for p in per_rank for b in p for s in b]
    assert all(len(b) == 3 for p in per_rank for b in p)
    assert len(flat) == len(set(flat))
    # groups of 10 (arctic A, train+val), 4 and 7 rows -> 3 + 1 + 2 full batches, cut to 6 = 2 per rank
    assert len(flat) == 18


# ------------------------------------------------------------------------------ determinism, weights


def test_epochs_are_seeded_permutations(store):
    a, b = loader(store), loader(store)
    e0, e0_again = epoch_ids(a), epoch_ids(b)
    assert e0 == e0_again
    e1 = epoch_ids(a)  # the loader moved on to epoch 1
    assert a.epoch == 2 and e1 != e0 and sorted(map(tuple, e1)) != sorted(map(tuple, e0))
    assert epoch_ids(loader(store, seed=6)) != e0
    c = loader(store)
    c.set_epoch(1)
    assert epoch_ids(c) == e1


def synthetic_groups(n_a=40, n_b1=90, n_b2=30):
    datasets = ["a"] * n_a + ["b"] * (n_b1 + n_b2)
    grids = ["g1"] * n_a + ["g1"] * n_b1 + ["g2"] * n_b2
    return datasets, grids


def test_dataset_weights_are_batch_probabilities():
    datasets, grids = synthetic_groups()
    sampler = GridBatchSampler(
        datasets, grids, batch_size=4, seed=3, dataset_weights={"a": 0.283, "b": 0.717}, batches_per_epoch=4000
    )
    batches = sampler.epoch_batches(0)
    assert len(batches) == 4000
    from_a = sum(datasets[b[0]] == "a" for b in batches) / len(batches)
    assert abs(from_a - 0.283) < 0.03  # 4 sigma of a binomial(4000, 0.283); fixed seed, so no flake
    b_batches = [b for b in batches if datasets[b[0]] == "b"]
    g2_share = sum(grids[b[0]] == "g2" for b in b_batches) / len(b_batches)
    assert abs(g2_share - 30 / 120) < 0.03  # within a dataset, grids by row count
    for batch in batches:
        assert len({(datasets[i], grids[i]) for i in batch}) == 1
    # The first pass over dataset a (10 batches) repeats no segment.
    a_rows = [i for b in batches if datasets[b[0]] == "a" for i in b][:40]
    assert sorted(a_rows) == list(range(40))


def test_unweighted_datasets_are_not_drawn_and_bad_weights_are_refused():
    datasets, grids = synthetic_groups()
    sampler = GridBatchSampler(datasets, grids, batch_size=4, seed=0, dataset_weights={"b": 1.0})
    assert len(sampler) == 90 // 4 + 30 // 4  # default: the natural epoch of the weighted datasets
    assert all(datasets[b[0]] == "b" for b in sampler.epoch_batches(2))
    with pytest.raises(ValueError, match="no segments here"):
        GridBatchSampler(datasets, grids, batch_size=4, dataset_weights={"hoi4d": 1.0})
    with pytest.raises(ValueError, match="not all zero"):
        GridBatchSampler(datasets, grids, batch_size=4, dataset_weights={"a": 0.0})


def test_weighted_loader_end_to_end(store):
    ld = loader(store, dataset_weights={"hot3d": 1.0}, batches_per_epoch=8, world_size=2, rank=0)
    batches = list(ld)
    assert len(batches) == len(ld) == 4
    assert all(store["cams"][s]["dataset"] == "hot3d" for b in batches for s in b.segment_ids)


# ------------------------------------------------------------------------------ resume


@pytest.mark.parametrize("weights", [None, {"arctic": 0.3, "hot3d": 0.7}])
def test_mid_epoch_resume_yields_exactly_the_remaining_batches(store, weights):
    full = loader(store, dataset_weights=weights, world_size=2, rank=1)
    full.set_epoch(3)
    expected = epoch_ids(full)
    first = loader(store, dataset_weights=weights, world_size=2, rank=1)
    first.set_epoch(3)
    taken = []
    for batch in first:
        taken.append(batch.segment_ids)
        if len(taken) == 2:
            break
    state = first.state_dict()
    assert (state["epoch"], state["batches_done"]) == (3, 2)
    resumed = loader(store, dataset_weights=weights, world_size=2, rank=1, num_workers=1, worker_type="process")
    resumed.load_state_dict(state)
    rest = epoch_ids(resumed)
    assert taken + rest == expected and len(rest) == len(expected) - 2
    assert resumed.state_dict()["epoch"] == 4  # and the next iteration is epoch 4


def test_resume_after_last_batch_starts_next_epoch_and_settings_must_match(store):
    ld = loader(store)
    for _ in ld:
        state = ld.state_dict()  # saved inside the loop, after the last batch too
    assert state["batches_done"] == len(ld)
    nxt = loader(store)
    nxt.load_state_dict(state)
    reference = loader(store)
    reference.set_epoch(1)
    assert epoch_ids(nxt) == epoch_ids(reference)
    with pytest.raises(ValueError, match="seed"):
        loader(store, seed=7).load_state_dict(state)
    with pytest.raises(ValueError, match="batch_size"):
        loader(store, batch_size=2).load_state_dict(state)


# ------------------------------------------------------------------------------ values


def test_batch_values_equal_hand_computed_targets(store):
    first = store["first"]
    ld = loader(store, split="train", datasets=["arctic"], batch_size=9, shuffle=False, drop_last=False)
    batch = next(iter(ld))
    i = batch.segment_ids.index(first)
    grid, row, index = store["features"][first]
    assert batch.num_frames == T and batch.padded_wh == (48, 32)
    np.testing.assert_array_equal(batch.features[i].numpy(), feature_value(index, (C,) + feat.parse_grid(grid)))
    assert batch.intrinsics[i].tolist() == [100.0, 120.0, 20.0, 15.0]
    assert batch.image_size[i].tolist() == [40.0, 30.0]
    tg = batch.targets
    j0, o0, p0, b0, j1 = store["hands"]
    presence = np.zeros((T, 2), bool)
    presence[0, 0] = presence[2, 1] = True
    np.testing.assert_array_equal(tg.presence[i].numpy(), presence)
    np.testing.assert_array_equal(tg.joints3d[i, 0, 0].numpy(), j0)
    np.testing.assert_array_equal(tg.joints3d[i, 2, 1].numpy(), j1)
    np.testing.assert_array_equal(tg.transl[i, 0, 0].numpy(), j0[0])
    # u = fx x / z + cx, v = fy y / z + cy, normalised by the padded frame (48, 32)
    u = 100.0 * j0[:, 0] / j0[:, 2] + 20.0
    v = 120.0 * j0[:, 1] / j0[:, 2] + 15.0
    np.testing.assert_allclose(tg.joints2d[i, 0, 0].numpy(), np.stack([u / 48.0, v / 32.0], -1), rtol=1e-5)
    onscreen = (u >= 0) & (u < 40) & (v >= 0) & (v < 30) & (j0[:, 2] > 0.01)
    np.testing.assert_array_equal(tg.joints_onscreen[i, 0, 0].numpy(), onscreen)
    u1 = 100.0 * j1[:, 0] / np.maximum(j1[:, 2], 0.01) + 20.0
    v1 = 120.0 * j1[:, 1] / np.maximum(j1[:, 2], 0.01) + 15.0
    on1 = (u1 >= 0) & (u1 < 40) & (v1 >= 0) & (v1 < 30) & (j1[:, 2] > 0.01)
    assert not on1[5] and not on1[6] and on1.sum() >= 10
    np.testing.assert_array_equal(tg.joints_onscreen[i, 2, 1].numpy(), on1)
    np.testing.assert_array_equal(tg.global_orient[i, 0, 0].numpy(), o0)
    np.testing.assert_array_equal(tg.hand_pose[i, 0, 0].numpy(), p0)
    np.testing.assert_array_equal(tg.betas[i, 0, 0].numpy(), b0)
    assert not tg.joints_onscreen[i, 1].any() and not tg.presence[[k for k in range(len(batch)) if k != i]].any()


def test_joints_only_row_has_no_mano(store):
    ld = loader(store, split="train", datasets=["arctic"], batch_size=9, shuffle=False, drop_last=False)
    batch = next(iter(ld))
    i = batch.segment_ids.index(store["first"])
    tg = batch.targets
    assert bool(tg.has_mano[i, 0, 0]) and not bool(tg.has_mano[i, 2, 1])
    assert bool(tg.presence[i, 2, 1]) and bool(tg.visible[i, 2, 1])
    assert int(tg.has_mano.sum()) == 1
    assert torch.isnan(tg.global_orient[i, 2, 1]).all()  # no label: NaN, zeroed by Targets.finite()


def test_batch_trains_the_decoder(store, tmp_path):
    from vidihand.decoder import DecoderConfig, HandDecoder
    from vidihand.decoder.losses import decoder_loss, training_solve_mask
    from vidihand.hands.mano import load_hand_models
    from vidihand.hands.synthetic import write_synthetic_mano

    write_synthetic_mano(tmp_path, seed=0)
    torch.manual_seed(0)
    cfg = DecoderConfig.tiny(
        in_channels=C, width=32, ffn_dim=64, ray_hidden=32, offset_hidden=32, reg_hidden=32, vis_hidden=16
    )
    model = HandDecoder(cfg, load_hand_models(tmp_path))
    batch = next(iter(loader(store, split="train", datasets=["arctic"], batch_size=2, shuffle=False)))
    features = batch.features.float()
    out = model(
        features,
        batch.intrinsics,
        batch.num_frames,
        solve_mask=training_solve_mask(batch.targets, features.shape[-2:]),
        image_size=batch.image_size,
    )
    assert out.image_wh == batch.padded_wh  # targets and predictions normalised by the same frame
    loss = decoder_loss(out, batch.targets, batch.intrinsics)
    loss.total.backward()
    assert torch.isfinite(loss.total) and loss.terms["joints3d"] > 0


# ------------------------------------------------------------------------------ catalog errors


def test_incomplete_tap_is_refused_unless_skipped(tmp_path):
    z = make_store(tmp_path, incomplete=2)
    with pytest.raises(ValueError, match="2 segment\\(s\\) have no complete features"):
        build_catalog(z["feat_root"], z["seg_root"], TAP)
    cat = build_catalog(z["feat_root"], z["seg_root"], TAP, skip_incomplete=True)
    assert len(cat) == len(z["cams"]) - 2
    with pytest.raises(ValueError, match="was not extracted"):
        build_catalog(z["feat_root"], z["seg_root"], "L9_s9")


def test_buffer_pool_reuses_only_released_buffers():
    from vidihand.data.buffers import BufferPool

    pool = BufferPool(capacity=4)
    a = pool.take((2, 3), torch.float16)
    a.fill_(1)
    view = a.permute(1, 0)  # a view alone keeps the buffer busy
    del a
    b = pool.take((2, 3), torch.float16)
    assert pool.allocations == 2 and b.data_ptr() != view.data_ptr()
    ptr = view.data_ptr()
    del view
    c = pool.take((3, 2), torch.float16)  # released: same memory, new shape
    assert pool.allocations == 2 and c.data_ptr() == ptr
    d = pool.take((4, 4), torch.float16)  # larger than any buffer: a new one
    assert pool.allocations == 3 and d.shape == (4, 4)


def test_held_batches_are_never_overwritten(store):
    """Batches kept by the trainer keep their bytes while the loader recycles released buffers."""
    ld = loader(store, drop_last=False, num_workers=2, worker_type="thread", prefetch_factor=1)
    held = list(ld) + list(ld)  # two epochs, every batch kept
    for batch in held:
        for i, sid in enumerate(batch.segment_ids):
            grid, _, index = store["features"][sid]
            np.testing.assert_array_equal(batch.features[i].numpy(), feature_value(index, (C,) + feat.parse_grid(grid)))
    for batch in ld:  # released as we go: buffers come back
        pass
    assert ld.reader.buffers.allocations < len(held) + len(ld)


def test_parallel_segment_reads_and_fork_after_use(store):
    """io_threads reads a batch's segments in parallel; a process worker forked after the parent
    used its reader makes its own threads (the parent's do not survive a fork)."""
    from vidihand.data import FeatureLoader

    reference = [b.features for b in loader(store, batch_size=4)]
    threaded = loader(store, batch_size=4, io_threads=3)
    got = [b.features for b in threaded]
    assert all(torch.equal(a, b) for a, b in zip(reference, got)) and len(got) == len(reference)
    forked = FeatureLoader(threaded.reader, threaded.sampler, num_workers=1, worker_type="process")
    forked.set_epoch(0)
    assert all(torch.equal(a, b.features) for a, b in zip(reference, forked))
