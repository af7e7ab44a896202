"""An artifact's bookkeeping on an object store (moto's S3 server on 127.0.0.1): artifact.json,
completion records and their index, failures, run records, the lease, force=true's clear; the
request counts that keep status and resume cheap at scale; a run tree copied between a disk
and a bucket is recognised."""

from __future__ import annotations

import pytest

from cache_schema import artifact as art
from cache_schema import records
from cache_schema.storage import storage_for


@pytest.fixture
def root(s3_bucket):
    return f"s3://{s3_bucket}/runs/arctic/features"


def entries(first: int, n: int) -> list[dict]:
    return [records.entry(f"d/s/{i:06d}", f"sum{i}", {"frames": i}) for i in range(first, first + n)]


def test_meta_records_failures_and_run_records_on_the_store(root):
    meta, created = art.open_or_create(root, "feature_cache", 1, {"p": 1})
    assert created and art.read_meta(root).provenance == meta.provenance
    assert art.open_or_create(root, "feature_cache", 1, {"p": 1}) == (meta, False)
    with pytest.raises(art.ProvenanceMismatch, match="p: 1 -> 2"):
        art.open_or_create(root, "feature_cache", 1, {"p": 2})
    for k in range(4):
        art.write_done_many(root, entries(10 * k, 10))
    assert len(art.list_done(root)) == 40
    assert art.read_done(root, "d/s/000013")["info"] == {"frames": 13}
    art.remove_done_many(root, ["d/s/000013", "d/s/000020"])
    assert len(art.list_done(root)) == 38 and art.read_done(root, "d/s/000013") is None
    assert art.read_done(root, "d/s/000014")["checksum"] == "sum14"  # its batch record was rewritten
    art.write_failures(root, [{"item": "d/s/000013", "error": "boom"}])
    assert art.read_failures(root) == [{"item": "d/s/000013", "error": "boom"}]
    art.write_run_record(root, {"stage": "extract", "ran": 40})
    art.write_run_record(root, {"stage": "extract", "ran": 2})
    assert [r["ran"] for r in art.read_run_records(root)] == [40, 2]
    art.write_finalized(root, ["a", "b"])
    assert art.read_finalized(root) == art.stable_hash(["a", "b"])


def test_status_reads_the_index_and_the_records_written_since(root):
    """The scale bound on the store: after the index is saved, a status is one listing of done/
    and one read of the index, whatever the number of items; each record written since costs one
    read (and the changed index one write)."""
    art.open_or_create(root, "feature_cache", 1, {"p": 1})
    for k in range(30):
        art.write_done_many(root, entries(100 * k, 100))  # 3000 items, 30 record files
    store = storage_for(root)
    before = store.requests
    assert len(records.CompletionIndex.load(root)) == 3000  # builds and saves the index
    first = store.requests - before
    assert first == 1 + 1 + 30 + 1  # list, index (absent), 30 records, save
    before = store.requests
    assert len(records.CompletionIndex.load(root)) == 3000
    assert store.requests - before == 2  # list + index: no request per item or per record
    art.write_done_many(root, entries(5000, 100))
    art.write_done_many(root, entries(6000, 100))
    before = store.requests
    assert len(records.CompletionIndex.load(root)) == 3200
    assert store.requests - before == 2 + 2 + 1  # list + index, the two new records, the save


def test_a_second_writer_is_refused_naming_the_holder_and_release_frees_it(root):
    lock = art.ArtifactLock(root, heartbeat_s=1, stale_after_s=30).acquire()
    try:
        with pytest.raises(art.LockHeld, match=r"another run is writing this artifact \(host .*pid \d+"):
            art.ArtifactLock(root, heartbeat_s=1, stale_after_s=30).acquire()
        lock.ensure_held()
    finally:
        lock.release()
    art.ArtifactLock(root, heartbeat_s=1, stale_after_s=30).acquire().release()


def test_force_clears_the_prefix_but_not_the_lock(root):
    art.open_or_create(root, "feature_cache", 1, {"p": 1})
    art.write_done_many(root, entries(0, 5))
    store = storage_for(root)
    store.put("features.zarr/c/0/0/0/0/0", b"shard")
    lock = art.ArtifactLock(root, heartbeat_s=1, stale_after_s=30).acquire()
    try:
        _, created = art.open_or_create(root, "feature_cache", 1, {"p": 2}, force=True)
        assert created
        assert sorted(store.list()) == [".lock", "artifact.json"] and art.list_done(root) == []
    finally:
        lock.release()


def test_a_prefix_holding_foreign_objects_is_refused(root):
    storage_for(root).put("notes.txt", b"mine")
    with pytest.raises(art.ArtifactError, match=r"holds objects \(notes.txt\) and no artifact.json"):
        art.open_or_create(root, "feature_cache", 1, {"p": 1})


def test_a_tree_copied_between_a_disk_and_a_bucket_is_recognised(root, tmp_path):
    """Records name items and files by path relative to the artifact, so a copy either way (what
    `aws s3 sync` does: same bytes, new mtimes and ETags) is complete on arrival."""
    local = tmp_path / "features"
    art.open_or_create(local, "feature_cache", 1, {"p": 1})
    art.write_done_many(local, entries(0, 7))
    store, disk = storage_for(root), storage_for(local)
    for key in disk.list():
        store.put(key, disk.read(key))
    assert art.read_meta(root).provenance == art.read_meta(local).provenance
    assert art.list_done(root) == art.list_done(local) and len(art.list_done(root)) == 7
    back = tmp_path / "back"
    for key in store.list():
        storage_for(back).put(key, store.read(key))
    assert art.list_done(back) == art.list_done(local)
    assert art.open_or_create(back, "feature_cache", 1, {"p": 1})[1] is False


def test_a_copied_trees_data_stamps_are_settled_then_restamped(root, tmp_path):
    """Data files stamped on a disk (size, mtime) and synced to a bucket (size, ETag): the stamps
    no longer hold; once a stage has checked the items by checksum, `restamp_items` rewrites their
    record with the bucket's stamps, in place (the same record name), and they hold again."""
    local = tmp_path / "features"
    art.open_or_create(local, "feature_cache", 1, {"p": 1})
    shard = local / "shards" / "s0.bin"
    shard.parent.mkdir(parents=True)
    shard.write_bytes(b"features of two segments")
    stamped = [records.entry(f"d/s/{i:06d}", f"sum{i}", {}, [records.stamp(local, shard)]) for i in range(2)]
    art.write_done_many(local, stamped)
    store, disk = storage_for(root), storage_for(local)
    for key in disk.list():
        store.put(key, disk.read(key))
    index = art.completion_index(root)
    rows = index.positions(["d/s/000000", "d/s/000001"])
    assert not index.stamps_hold(rows).any()  # the ETag is not the disk's mtime
    names = store.list("done/")
    art.restamp_done(root, [index.record(int(r)) for r in rows])
    index = art.completion_index(root)
    assert index.stamps_hold(index.positions(["d/s/000000", "d/s/000001"])).all()
    assert sorted(store.list("done/")) == sorted(names)  # the same record, rewritten in place
    assert [index.record(int(r))["checksum"] for r in rows] == ["sum0", "sum1"]


def test_a_run_whose_lease_was_taken_over_stops(root):
    lock = art.ArtifactLock(root, heartbeat_s=10, stale_after_s=30).acquire()
    try:
        storage_for(root).put(".lock", b'{"host": "elsewhere", "pid": 1, "token": "theirs"}')
        assert not lock.renew()  # the next heartbeat finds another ETag
        with pytest.raises(art.LockLost, match="another run took this artifact's lease over"):
            lock.ensure_held()
    finally:
        lock.release()
    assert b"theirs" in storage_for(root).read(".lock")  # the winner's lease is left alone
