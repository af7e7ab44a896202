"""The node-local feature cache (cache_schema/node_cache.py): shard files fetched whole from the
artifact's storage (moto's S3 server on 127.0.0.1, or a local folder standing for a slow shared
one), verified on fill, evicted least-recently-used within the limit, one download per shard per
node, a damaged copy fetched again; the loader's batches are the same bytes with it."""

from __future__ import annotations

import multiprocessing

import pytest
import torch
from node_cache_worker import fetch_all
from test_loader import loader, make_store

from cache_schema.node_cache import NodeCache, NodeCacheError
from cache_schema.storage import Stamp, open_storage

SHARD = 1000  # bytes per fake shard


def fill_bucket(store, n: int) -> list[str]:
    keys = [f"features.zarr/L1/c/{i}/0/0/0/0" for i in range(n)]
    for i, key in enumerate(keys):
        store.put(key, bytes([i]) * SHARD)
    return keys


@pytest.fixture
def remote(s3_bucket):
    return open_storage(f"s3://{s3_bucket}/runs/features")


def test_one_download_then_hits_and_the_bytes_are_the_objects(remote, tmp_path):
    keys = fill_bucket(remote, 3)
    cache = NodeCache(remote, tmp_path / "cache", limit_bytes=10 * SHARD)
    for _ in range(3):
        for i, key in enumerate(keys):
            assert cache.fetch(key).read_bytes() == bytes([i]) * SHARD
    assert cache.downloads == 3 and cache.hits == 6
    cache.close()


def test_lru_eviction_keeps_the_cache_within_its_limit(remote, tmp_path):
    keys = fill_bucket(remote, 4)
    cache = NodeCache(remote, tmp_path / "cache", limit_bytes=int(2.5 * SHARD))
    for key in keys[:2]:
        cache.fetch(key)
    cache.fetch(keys[0])  # keys[1] is now the least recently used
    cache.fetch(keys[2])
    cached = {p.name for _, _, p in cache.cached()}
    assert sum(size for _, size, _ in cache.cached()) <= 2.5 * SHARD
    assert cache.local(keys[0]).exists() and cache.local(keys[2]).exists() and not cache.local(keys[1]).exists()
    assert len(cached) <= 2
    with pytest.raises(NodeCacheError, match=r"does not fit data.cache_limit_gb"):
        NodeCache(remote, tmp_path / "small", limit_bytes=SHARD // 2).fetch(keys[3])
    cache.close()


def test_a_damaged_copy_is_fetched_again_and_a_replaced_object_is_named(remote, tmp_path):
    keys = fill_bucket(remote, 1)
    cache = NodeCache(remote, tmp_path / "cache", limit_bytes=10 * SHARD)
    path = cache.fetch(keys[0])
    path.write_bytes(b"\xff" * SHARD)  # same size, other bytes, a new mtime
    assert cache.fetch(keys[0]).read_bytes() == bytes([0]) * SHARD and cache.downloads == 2
    recorded = remote.stat(keys[0])
    assert cache.fetch(keys[0], expected=recorded).read_bytes() == bytes([0]) * SHARD  # the recorded version
    remote.put(keys[0], bytes([7]) * SHARD)  # replaced under its record (same size)
    other = NodeCache(remote, tmp_path / "other-node", limit_bytes=10 * SHARD)
    with pytest.raises(NodeCacheError, match=r"it was replaced or damaged since it was written"):
        other.fetch(keys[0], expected=recorded)
    assert not other.local(keys[0]).exists()  # nothing unverified is cached
    cache.close()
    other.close()


def test_two_processes_of_a_node_download_each_shard_once(remote, s3_server, tmp_path):
    keys = fill_bucket(remote, 6)
    ctx = multiprocessing.get_context("spawn")  # obstore's runtime does not survive a fork
    out = ctx.Queue()
    procs = [
        ctx.Process(
            target=fetch_all, args=(remote.url, s3_server.env(), str(tmp_path / "cache"), keys, 100 * SHARD, out)
        )
        for _ in range(2)
    ]
    for p in procs:
        p.start()
    downloads = [out.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=60)
    assert sum(downloads) == len(keys), downloads


def test_batches_are_identical_through_a_cache_smaller_than_the_features(tmp_path):
    """The loader over a feature cache read in place, and through a node cache holding about one
    shard at a time (LRU evictions on every batch): the same batches, bit for bit."""
    store = make_store(tmp_path / "run")
    shards = [p for p in (store["feat_root"]).rglob("c/*/0/0/0/0") if p.is_file()]
    biggest = max(p.stat().st_size for p in shards)
    settings = {"cache_dir": tmp_path / "node", "limit_bytes": biggest + 1, "depth": 2}
    plain = list(loader(store)) + list(loader(store, seed=6))
    cached_loader = loader(store, node_cache=settings)
    cached = list(cached_loader) + list(loader(store, seed=6, node_cache=settings))
    assert len(plain) == len(cached) > 2
    assert [b.segment_ids for b in plain] == [b.segment_ids for b in cached]
    for a, b in zip(plain, cached):
        assert torch.equal(a.features, b.features)
    node = cached_loader.reader.node_cache()
    assert node.downloads >= len(shards)  # every shard came through the cache, some more than once
    assert sum(size for _, size, _ in node.cached()) <= biggest + 1  # the limit held


def test_a_stamp_mismatch_is_not_a_hit(tmp_path):
    local = open_storage(tmp_path / "root")
    local.put("k", b"abc")
    cache = NodeCache(local, tmp_path / "cache", limit_bytes=100)
    cache.fetch("k")
    local.put("k", b"xyz")  # same size, a new version
    assert cache.fetch("k", expected=local.stat("k")).read_bytes() == b"xyz"
    assert cache.fetch("k", expected=Stamp(3, local.stat("k").version)).read_bytes() == b"xyz"
    assert cache.downloads == 2


def test_a_full_disk_evicts_the_rest_or_fails_naming_the_folder(tmp_path, monkeypatch):
    import builtins
    import errno

    local = open_storage(tmp_path / "root")
    for name in "abc":
        local.put(name, name.encode() * SHARD)
    cache = NodeCache(local, tmp_path / "cache", limit_bytes=10 * SHARD)
    cache.fetch("a"), cache.fetch("b")
    real_open, failures = builtins.open, []

    def full_once(path, mode="r", *args, **kwargs):
        if "wb" in mode and ".tmp" in str(path) and len(failures) < budget[0]:
            failures.append(path)
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_open(path, mode, *args, **kwargs)

    budget = [1]
    monkeypatch.setattr(builtins, "open", full_once)
    assert cache.fetch("c").read_bytes() == b"c" * SHARD  # made room: the others went
    assert not cache.local("a").exists() and not cache.local("b").exists()
    budget[0] = 10
    cache.invalidate("c")
    with pytest.raises(NodeCacheError, match=str(cache.folder) + r": cannot store c .*No space left"):
        cache.fetch("c")


def test_predict_through_the_node_cache_writes_the_bytes_of_predict_in_place(s3_bucket, tmp_path, monkeypatch):
    """predict's actor reading features in place (ranged GETs on the bucket) and through a node cache
    whose folder is relative (under this node's scratch): the same prediction files, byte for byte,
    with each shard downloaded once."""
    from test_loader import TAP, C

    from cache_schema import predictions as preds
    from cache_schema.storage import location, upload_tree
    from stages.predict import open_node_cache, predict_item
    from vidihand.decoder import DecoderConfig, HandDecoder
    from vidihand.hands.mano import load_hand_models
    from vidihand.hands.synthetic import write_synthetic_mano

    store = make_store(tmp_path / "local")
    features = location(f"s3://{s3_bucket}/runs/predict/features")
    upload_tree(store["feat_root"], features)
    write_synthetic_mano(tmp_path / "mano", seed=0)
    torch.manual_seed(0)
    config = DecoderConfig.tiny(
        in_channels=C, width=32, ffn_dim=64, ray_hidden=32, offset_hidden=32, reg_hidden=32, vis_hidden=16
    )
    model = HandDecoder(config, load_hand_models(tmp_path / "mano")).eval()
    monkeypatch.setenv("VIDIHAND_SCRATCH", str(tmp_path / "node-scratch"))
    settings = {"cache_dir": "feature-cache", "limit_bytes": 10**9, "depth": 2}
    node_cache = open_node_cache({"features_root": str(features), "node_cache": settings})
    assert node_cache.folder.parent == tmp_path / "node-scratch" / "feature-cache"
    contexts = {
        "in-place": {"model": model, "device": torch.device("cpu")},
        "cached": {"model": model, "device": torch.device("cpu"), "node_cache": node_cache, "readers": {}},
    }
    segments = sorted(store["features"].items())
    manifests = []
    for name, context in contexts.items():
        (tmp_path / name).mkdir()
        for sid, (grid, row, _) in segments:
            payload = dict(segment_id=sid, grid=grid, row=row, item_id=sid, root=str(tmp_path / name), tap=TAP)
            payload |= dict(features_root=str(features), segments_root=str(store["seg_root"]))
            manifests.append(predict_item(context, payload))
    for sid, _ in segments:
        plain = preds.item_path(tmp_path / "in-place", sid).read_bytes()
        assert preds.item_path(tmp_path / "cached", sid).read_bytes() == plain, sid
    shards = {key for key in features.rglob_files() if "/c/" in key}
    fetched = [m["node_cache"] for m in manifests if "node_cache" in m]
    assert len(fetched) == len(segments) and sum(f["downloads"] for f in fetched) == len(shards)
    assert sum(f["hits"] for f in fetched) == len(segments) - len(shards)
    assert len([p for _, _, p in node_cache.cached()]) == len(shards)
