"""One contract for every `Storage`: a local folder, memory, S3 (moto's server on 127.0.0.1,
tests/s3server.py), Azure Blob (Azurite) and GCS (fake-gcs-server; tests/emulators.py). Each test
runs against all of them (GCS: the read side only, see `GCS_LACKS` in tests/emulators.py), so
code written against `Storage` (records, tables, the artifact, the writer lock) behaves the same
whatever holds the bytes."""

from __future__ import annotations

import hashlib
import json
import socket
import subprocess
import sys
import threading

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from emulators import GCS_LACKS

from cache_schema import storage as st


@pytest.fixture(params=["local", "memory", "s3", "gcs", "azure"])
def store(request, tmp_path) -> st.Storage:
    if request.param == "local":
        return st.open_storage(tmp_path / "root")
    if request.param == "memory":
        return st.MemoryStorage()
    if request.param == "gcs":
        pytest.skip(GCS_LACKS)
    if request.param == "azure":
        container = request.getfixturevalue("az_container")
        return st.open_storage(f"az://{container}/runs/arctic")  # http: the emulator mode allows it
    bucket = request.getfixturevalue("s3_bucket")
    return st.open_storage(f"s3://{bucket}/runs/arctic")


# --------------------------------------------------------------------------- bytes


def test_a_put_is_read_back_whole_and_stamped(store):
    stamp = store.put("done/a.json", b'{"x": 1}')
    assert stamp.size == 8 and store.stat("done/a.json") == stamp
    assert store.read("done/a.json") == b'{"x": 1}'
    assert store.read_stamped("done/a.json") == (b'{"x": 1}', stamp)
    assert store.exists("done/a.json") and not store.exists("done/b.json")
    assert store.stat("done/b.json") is None
    with pytest.raises(st.MissingObject, match="not found"):
        store.read("done/b.json")


def test_a_ranged_read_returns_exactly_the_range(store):
    store.put("shard", bytes(range(256)))
    assert store.read_range("shard", 10, 5) == bytes([10, 11, 12, 13, 14])
    assert store.read_range("shard", 250, 6) == bytes(range(250, 256))
    assert store.read_range("shard", 0, 0) == b""
    with pytest.raises(st.MissingObject):
        store.read_range("absent", 0, 4)


def test_a_second_put_replaces_the_object_whole_with_a_new_version(store):
    first = store.put("k", b"one")
    second = store.put("k", b"two!")
    assert store.read("k") == b"two!" and second.size == 4
    assert second != first and store.stat("k") == second
    assert store.stamp("k")[0] == 4 and isinstance(store.stamp("k")[1], int)
    assert store.stamp("k")[1] == st.version_token(second)


def test_an_atomic_write_is_all_or_nothing(store):
    store.put("table.parquet", b"old")
    with pytest.raises(RuntimeError, match="writer failed"):
        with store.atomic_write("table.parquet") as fh:
            fh.write(b"half of the new")
            raise RuntimeError("writer failed")
    assert store.read("table.parquet") == b"old"
    assert sorted(store.list()) == ["table.parquet"]  # no temporary file left in view
    table = pa.table({"a": [1, 2, 3]})
    with store.atomic_write("table.parquet") as fh:
        pq.write_table(table, fh)
    assert store.read_with("table.parquet", pq.read_table).equals(table)
    assert store.sha256("table.parquet") == hashlib.sha256(store.read("table.parquet")).hexdigest()


def test_create_is_create_if_absent(store):
    made = store.create("runs/r1.json", b"first")
    with pytest.raises(st.ObjectExists, match="already exists"):
        store.create("runs/r1.json", b"second")
    assert store.read("runs/r1.json") == b"first" and store.stat("runs/r1.json") == made


def test_of_several_creators_exactly_one_wins(store):
    outcomes = []

    def create(i: int) -> None:
        try:
            store.create("claim", str(i).encode())
            outcomes.append(i)
        except st.ObjectExists:
            outcomes.append(None)

    threads = [threading.Thread(target=create, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    winners = [o for o in outcomes if o is not None]
    assert len(winners) == 1 and store.read("claim") == str(winners[0]).encode()


def test_swap_replaces_only_the_version_that_was_read(store):
    read = store.put("lease", b"v1")
    now = store.swap("lease", b"v2", read)
    assert store.read("lease") == b"v2" and now != read
    with pytest.raises(st.VersionMismatch, match="changed since it was read"):
        store.swap("lease", b"v3", read)  # the stamp of a version that is gone
    assert store.read("lease") == b"v2"
    store.delete("lease")
    # gone: MissingObject on disk and in memory; S3 answers an If-Match on a missing key with 412
    # (moto) or 404, so a caller treats both as "not the version I read" (as the lease does)
    with pytest.raises((st.MissingObject, st.VersionMismatch)):
        store.swap("lease", b"v4", now)
    assert not store.exists("lease")


def test_of_several_swappers_of_one_version_exactly_one_wins(store):
    read = store.put("lease", b"v0")
    outcomes = []

    def swap(i: int) -> None:
        try:
            store.swap("lease", f"v{i + 1}".encode(), read)
            outcomes.append(i)
        except st.VersionMismatch:
            outcomes.append(None)

    threads = [threading.Thread(target=swap, args=(i,)) for i in range(5)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    winners = [o for o in outcomes if o is not None]
    assert len(winners) == 1 and store.read("lease") == f"v{winners[0] + 1}".encode()


def test_list_list_dir_and_delete(store):
    for key in ("done/a.json", "done/b.json", "done/sub/c.json", "artifact.json"):
        store.put(key, key.encode())
    assert sorted(store.list("done")) == ["done/a.json", "done/b.json", "done/sub/c.json"]
    assert sorted(store.list()) == ["artifact.json", "done/a.json", "done/b.json", "done/sub/c.json"]
    assert store.list("done")["done/a.json"] == store.stat("done/a.json")
    assert store.list("nothing") == {}
    assert store.list_dir("") == (["artifact.json"], ["done"])
    assert store.list_dir("done") == (["a.json", "b.json"], ["sub"])
    assert store.any_under("done") and not store.any_under("nothing")
    stamps = store.stamps(["done/a.json", "done/gone.json"])
    assert stamps == {"done/a.json": store.stat("done/a.json"), "done/gone.json": None}
    store.delete("done/a.json")
    store.delete("done/a.json")  # a missing key is not an error
    assert sorted(store.list("done")) == ["done/b.json", "done/sub/c.json"]


def test_clear_deletes_all_but_what_it_keeps(store):
    for key in ("artifact.json", "done/a.json", "items/x/y.bin", ".lock", "failures.json"):
        store.put(key, b"x")
    store.clear(lambda name: name == ".lock", commit="artifact.json", first="done")
    store.finish_clear(lambda name: name == ".lock", "artifact.json")
    assert sorted(store.list()) == [".lock"]


# --------------------------------------------------------------------------- the writer lock


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_a_held_lock_refuses_a_second_writer_and_release_frees_it(store):
    first = store.lock("", heartbeat_s=60, stale_after_s=180).acquire()
    try:
        with pytest.raises(st.LeaseHeld, match=r"another run is writing this artifact \(host .*, pid \d+"):
            store.lock("", heartbeat_s=60, stale_after_s=180).acquire()
        assert first.holder()["token"] == first.token and first.renew()
        first.ensure_held()
    finally:
        first.release()
    assert not store.exists(".lock")
    store.lock("", heartbeat_s=60, stale_after_s=180).acquire().release()


def test_the_lock_of_a_dead_holder_is_taken_over(store):
    dead = {"host": socket.gethostname(), "pid": _dead_pid(), "token": "gone", "started": "earlier"}
    store.put(".lock", json.dumps(dead).encode())
    lock = store.lock("", heartbeat_s=60, stale_after_s=180).acquire()
    try:
        assert lock.holder()["token"] == lock.token and lock.renew()
    finally:
        lock.release()
    assert not store.exists(".lock")


def test_a_lock_taken_over_by_another_run_knows_it_lost(store):
    lock = store.lock("", heartbeat_s=60, stale_after_s=180).acquire()
    other = {"host": "elsewhere", "pid": 1, "token": "theirs", "started": "now"}
    store.put(".lock", json.dumps(other).encode())  # what a taker that judged it stale writes
    assert not lock.renew()
    with pytest.raises(st.LeaseLost, match="stopped writing"):
        lock.ensure_held()
    lock.release()  # never deletes the other run's lock
    assert json.loads(store.read(".lock"))["token"] == "theirs"


# --------------------------------------------------------------------------- memory only


def test_memory_versions_look_like_etags_and_count_requests():
    store = st.MemoryStorage("memory://unit/")
    stamp = store.put("a", b"1")
    assert stamp.version.startswith('"') and store.url == "memory://unit"
    assert store.describe("a") == "memory://unit/a" and store.where("a") == "memory://unit/a"
    before = store.requests
    store.read("a"), store.stat("a"), store.list()
    assert store.requests - before == 3
    assert store.version_field == "version" and store.version_of(stamp) == stamp.version


def test_an_artifact_lock_and_records_run_on_memory():
    from cache_schema import artifact as art

    store = st.MemoryStorage()
    with art.ArtifactLock(store, heartbeat_s=10, stale_after_s=30) as lock:
        with pytest.raises(art.LockHeld, match="another run is writing this artifact"):
            art.ArtifactLock(store, heartbeat_s=10, stale_after_s=30).acquire()
        lock.ensure_held()
        art.write_meta(store, art.ArtifactMeta("segments", 1, "p", {}, {}))
        art.write_failures(store, [{"item": "a", "error": "boom"}])
        assert art.read_meta(store).schema == "segments"
        assert art.read_failures(store) == [{"item": "a", "error": "boom"}]
        art.clear_artifact(store)
        assert sorted(store.list()) == [".lock"]
    assert store.list() == {}


# --------------------------------------------------------------------------- files of libraries


def test_a_staged_folder_appears_whole_with_its_last_file(store):
    with store.staged_folder("checkpoints/step_1", last=("state.json",)) as folder:
        (folder / "weights.bin").write_bytes(b"w")
        (folder / "state.json").write_text("{}")
    assert store.read("checkpoints/step_1/weights.bin") == b"w"
    assert store.read("checkpoints/step_1/state.json") == b"{}"
    with pytest.raises(RuntimeError):
        with store.staged_folder("checkpoints/step_2") as folder:
            (folder / "weights.bin").write_bytes(b"half")
            raise RuntimeError("killed")
    assert not store.exists("checkpoints/step_2/weights.bin")
    with store.staged_folder("checkpoints/step_1", last=("state.json",)) as folder:  # written again
        (folder / "weights.bin").write_bytes(b"w2")
        (folder / "state.json").write_text('{"again": 1}')
    assert store.read("checkpoints/step_1/weights.bin") == b"w2"
    assert not store.restore_folder("checkpoints/step_1", marker="state.json")  # nothing was left aside


def test_a_zarr_group_opened_for_append_on_an_empty_prefix_is_created(store):
    """What the segment store does first (zarr formats the store's name into the message of the
    group it did not find, so a store that cannot name itself fails here)."""
    import numpy as np
    import zarr

    if isinstance(store, st.MemoryStorage):
        pytest.skip("the memory store holds no zarr arrays")
    group = zarr.open_group(store.zarr_store("frames"), mode="a")
    group.create_array("x", shape=(4,), dtype="uint8")[:] = np.arange(4, dtype="uint8")
    assert str(store.zarr_store("frames"))  # the store names itself (obstore's Azure store could not)
    assert zarr.open_group(store.zarr_store("frames"), mode="r")["x"][:].tolist() == [0, 1, 2, 3]
    assert store.exists("frames/zarr.json")


def test_copy_in_leaves_the_source_and_a_reader_reads_ranges(store, tmp_path):
    source = tmp_path / "source.bin"
    source.write_bytes(bytes(range(100)))
    store.copy_in("bundle/decoder.bin", source)
    assert source.read_bytes() == bytes(range(100)) and store.read("bundle/decoder.bin") == bytes(range(100))
    reader = store.open_reader("bundle/decoder.bin")
    try:
        assert reader.size == 100 and reader.pread(3, 10) == bytes([10, 11, 12])
        buffer = bytearray(4)
        reader.read_into(memoryview(buffer), 96, "decoder.bin")
        assert bytes(buffer) == bytes([96, 97, 98, 99])
        with pytest.raises(OSError, match="early"):
            reader.read_into(memoryview(bytearray(8)), 96, "decoder.bin")
        before = reader.identity
    finally:
        reader.close()
    store.put("bundle/decoder.bin", b"replaced")
    again = store.open_reader("bundle/decoder.bin")
    assert again.identity != before
    again.close()
    with pytest.raises(FileNotFoundError):
        store.open_reader("bundle/absent.bin")
    folder = store.work_folder(".partial")
    assert folder == store.work_folder(".partial") and not str(folder).startswith(("s3:", "memory:"))


def test_an_appendable_file_keeps_earlier_bytes_and_shows_what_was_synced(store, tmp_path, monkeypatch):
    monkeypatch.setenv("VIDIHAND_SCRATCH", str(tmp_path / "scratch"))
    store.put("log/losses.jsonl", b"one\n")
    log = store.appendable("log/losses.jsonl")
    with open(log.path, "a") as fh:
        fh.write("two\n")
    log.sync()
    assert store.read("log/losses.jsonl") == b"one\ntwo\n"
    with open(log.path, "a") as fh:
        fh.write("three\n")
    log.close()
    assert store.read("log/losses.jsonl") == b"one\ntwo\nthree\n"
    fresh = store.appendable("log/new.jsonl")  # absent: starts empty, nothing written until a line is
    fresh.close()
    assert not store.exists("log/new.jsonl")


# --------------------------------------------------------------------------- GCS: what fake-gcs-server can hold


@pytest.fixture
def gcs(gcs_server, gcs_bucket):
    """A gs:// store whose objects the test seeds through the emulator's JSON upload (GCS_LACKS)."""

    def seed(key: str, data: bytes) -> None:
        gcs_server.upload(gcs_bucket, f"runs/arctic/{key}", data)

    return st.open_storage(f"gs://{gcs_bucket}/runs/arctic", {"allow_http": True}), seed


def test_gcs_reads_ranges_stats_lists_and_deletes(gcs):
    store, seed = gcs
    for key in ("done/a.json", "done/sub/c.json", "shard"):
        seed(key, key.encode() if key != "shard" else bytes(range(256)))
    data, stamp = store.read_stamped("done/a.json")
    assert data == b"done/a.json" and store.stat("done/a.json") == stamp and stamp.size == 11
    assert stamp.version.isdigit()  # the generation: what a GCS compare-and-swap matches on
    assert store.read_range("shard", 250, 6) == bytes(range(250, 256))
    assert store.read_range("shard", 10, 3) == bytes([10, 11, 12])
    assert sorted(store.list("done")) == ["done/a.json", "done/sub/c.json"]
    assert store.list_dir("") == (["shard"], ["done"]) and store.list_dir("done") == (["a.json"], ["sub"])
    assert store.any_under("done") and not store.any_under("nothing") and store.stat("absent") is None
    with pytest.raises(st.MissingObject):
        store.read_range("absent", 0, 4)
    store.delete("done/a.json")
    store.delete("done/a.json")  # a missing key is not an error
    assert sorted(store.list("done")) == ["done/sub/c.json"]
    seed("done/sub/c.json", b"replaced")
    assert store.stat("done/sub/c.json").version != store.stat("shard").version
    reader = store.open_reader("shard")
    try:
        assert reader.size == 256 and reader.pread(3, 100) == bytes([100, 101, 102])
    finally:
        reader.close()


def test_gcs_writes_the_emulator_refuses_fail_loudly_and_the_lock_is_not_taken(gcs):
    """The safe side of GCS_LACKS: a write that the server refuses is an error naming the key,
    never a silent success, so the writer lock is never believed held."""
    store, _ = gcs
    with pytest.raises(st.StorageError, match=r"gs://.*/runs/arctic/k: write failed"):
        store.put("k", b"v")
    with pytest.raises(st.StorageError, match=r"runs/arctic/\.lock"):
        store.lock("", heartbeat_s=60, stale_after_s=180).acquire()
    assert not store.exists("k") and not store.exists(".lock")
