"""The storage layer (cache_schema/storage/) and the lease (cache_schema/storage/lease.py), on a local
folder and on a real S3 API (moto's server on 127.0.0.1, tests/s3server.py)."""

from __future__ import annotations

import json
import threading
import time

import obstore
import pytest

from cache_schema import storage as st
from cache_schema.storage import Lease, LeaseHeld, LeaseLost


@pytest.fixture(params=["local", "s3"])
def store(request, tmp_path):
    if request.param == "local":
        return st.open_storage(tmp_path / "root")
    bucket = request.getfixturevalue("s3_bucket")
    return st.open_storage(f"s3://{bucket}/runs/arctic")


def test_open_storage_takes_paths_and_urls(tmp_path):
    assert isinstance(st.open_storage(tmp_path), st.LocalStorage)
    assert isinstance(st.open_storage(f"file://{tmp_path}"), st.LocalStorage)
    assert st.scheme_of("s3://lab/x") == "s3" and st.scheme_of("gcs://lab/x") == "gs"
    assert st.scheme_of("/data/s3:/x") is None
    with pytest.raises(st.StorageError, match="unsupported storage scheme 'ftp'"):
        st.open_storage("ftp://host/x")
    with pytest.raises(st.StorageError, match="names no bucket"):
        st.open_storage("s3:///prefix")


def test_read_write_list_delete(store):
    a = store.put("done/a.json", b'{"x": 1}')
    assert a.size == 8 and store.stat("done/a.json") == a
    assert store.read("done/a.json") == b'{"x": 1}'
    assert store.read_stamped("done/a.json") == (b'{"x": 1}', a)
    assert store.read_range("done/a.json", 2, 3) == b'x":'
    store.put("features.zarr/c/0/0", bytes(range(256)) * 4)
    assert sorted(store.list()) == ["done/a.json", "features.zarr/c/0/0"]
    assert list(store.list("done")) == ["done/a.json"]
    assert store.list("nothing") == {}
    store.delete("done/a.json")
    store.delete("done/a.json")  # a missing key is not an error
    assert store.stat("done/a.json") is None
    with pytest.raises(st.MissingObject, match="done/a.json: not found"):
        store.read("done/a.json")


def test_put_file_uploads_a_staged_file_whole(store, tmp_path):
    staged = tmp_path / "scratch" / "shard.bin"
    staged.parent.mkdir()
    staged.write_bytes(b"\x01" * 1000 + b"\x02" * 24)
    stamp = store.put_file("features.zarr/c/3/0/0/0/0", staged)
    assert stamp.size == 1024 and store.read("features.zarr/c/3/0/0/0/0") == b"\x01" * 1000 + b"\x02" * 24


def test_create_if_absent(store):
    first = store.create("done/.index", b"one")
    with pytest.raises(st.ObjectExists):
        store.create("done/.index", b"two")
    assert store.read("done/.index") == b"one" and store.stat("done/.index") == first


def test_compare_and_swap_on_the_version(store):
    first = store.put("lease", b"a")
    second = store.swap("lease", b"b", first)
    assert second != first and store.read("lease") == b"b"
    with pytest.raises(st.VersionMismatch):
        store.swap("lease", b"c", first)  # a stale version: refused, nothing written
    assert store.read("lease") == b"b"
    with pytest.raises((st.MissingObject, st.VersionMismatch)):  # S3 says 404 or 412 for an absent key
        store.swap("gone", b"x", first)


def test_local_versions_move_forward_within_one_clock_tick(tmp_path):
    store = st.open_storage(tmp_path)
    stamps = [store.put("k", b"same size") for _ in range(20)]
    assert len({s.version for s in stamps}) == 20  # never two writes with one version
    assert [int(s.version) for s in stamps] == sorted(int(s.version) for s in stamps)


def test_an_interrupted_upload_is_never_visible(s3_bucket):
    store = st.open_storage(f"s3://{s3_bucket}/p")

    def chunks():  # a multipart upload (iterable input) that dies after two parts
        yield b"\x00" * (5 << 20)
        yield b"\x01" * (5 << 20)
        raise KeyboardInterrupt("killed mid-upload")

    with pytest.raises(BaseException, match="killed mid-upload"):
        obstore.put(store._store, "features.zarr/c/0/0/0/0/0", chunks())
    assert store.stat("features.zarr/c/0/0/0/0/0") is None and store.list() == {}


def test_named_errors_for_a_missing_bucket_and_an_unreachable_endpoint(s3_bucket):
    missing = st.open_storage("s3://no-such-bucket-here/p")
    with pytest.raises(st.MissingBucket, match="s3://no-such-bucket-here: the bucket does not exist"):
        missing.check()
    with socket_closed() as port:
        options = {"config": {"endpoint": f"http://127.0.0.1:{port}"}, "max_retries": 2, "retry_timeout_s": 3}
        dead = st.open_storage(f"s3://{s3_bucket}/p", options)
        started = time.monotonic()
        with pytest.raises(st.Unreachable, match="the endpoint did not answer"):
            dead.read("x")
        assert time.monotonic() - started < 30  # bounded retries, then the error


def test_gcs_and_azure_roots_open_through_the_same_layer(monkeypatch):
    """gs:// and az:// go through the same obstore code as s3:// (no emulator of either runs here, so
    no request reaches a GCS API; an Azure request goes to a closed loopback port, in Azurite's
    account, and is named with the Azure endpoint's setting, not S3's)."""
    for name in [k for k in __import__("os").environ if k.startswith(("AZURE_", "GOOGLE_"))]:
        monkeypatch.delenv(name)
    gcs = st.open_storage("gs://lab/runs/arctic/")
    assert (gcs.scheme, gcs.bucket, gcs.prefix, gcs.url) == ("gs", "lab", "runs/arctic", "gs://lab/runs/arctic")
    assert gcs.describe("done/a.json") == "gs://lab/runs/arctic/done/a.json"
    with socket_closed() as port:
        options = {
            "config": {"use_emulator": "true", "endpoint": f"http://127.0.0.1:{port}/devstoreaccount1"},
            "allow_http": True,
            "max_retries": 1,
            "retry_timeout_s": 3,
        }
        azure = st.open_storage("az://container/runs/arctic", options)
        assert (azure.scheme, azure.bucket, azure.prefix) == ("az", "container", "runs/arctic")
        with pytest.raises(st.Unreachable) as raised:
            azure.read("x")
    message = str(raised.value)
    assert message.startswith("az://container/runs/arctic/x: the endpoint did not answer while trying to read")
    assert "AZURE_STORAGE_ENDPOINT" in message and "AWS_ENDPOINT_URL" not in message


def test_a_failure_below_zarr_is_named_in_one_line(s3_server, s3_bucket, monkeypatch):
    """zarr's ObjectStore reads and writes chunks through obstore itself; `named_error` turns what
    obstore raises there into the layer's errors, naming the request's URL (a worker's item
    failure is then one line, not obstore's debug dump). A denied chunk is an error, never a
    fill value."""
    import numpy as np
    import zarr
    from s3server import EndpointProxy

    proxy = EndpointProxy(s3_server.endpoint)
    try:
        monkeypatch.setenv("AWS_ENDPOINT_URL", proxy.endpoint)
        store = st.open_storage(f"s3://{s3_bucket}/p", {"max_retries": 1, "retry_timeout_s": 3})
        array = zarr.create_array(store.zarr_store("a.zarr"), shape=(4, 4), chunks=(2, 2), dtype="f4")
        array[:] = np.ones((4, 4), "f4")
        proxy.deny = ["a.zarr/c/1/1"]
        with pytest.raises(Exception) as raised:
            zarr.open_array(store.zarr_store("a.zarr", read_only=True))[:]
        named = st.named_error(raised.value)
        assert isinstance(
            named, st.AccessDenied
        ) and f"/{s3_bucket}/p/a.zarr/c/1/1: access denied while trying to read" in str(named)
        proxy.deny, proxy.drop = [], ["a.zarr/c/0/0"]
        with pytest.raises(Exception) as raised:
            array[:2, :2] = 2.0
        named = st.named_error(raised.value)
        assert isinstance(named, st.Unreachable) and "did not answer while trying to write" in str(named)
        assert "\n" not in str(named)
        assert st.named_error(ValueError("x")) is None
    finally:
        proxy.stop()


class socket_closed:
    """A loopback port nobody listens on."""

    def __enter__(self):
        import socket

        sock = socket.socket()
        sock.bind(("127.0.0.1", 0))
        self.port = sock.getsockname()[1]
        sock.close()
        return self.port

    def __exit__(self, *exc):
        return False


def test_options_and_messages_never_show_a_secret(s3_bucket):
    secret = "s3cr3t-never-printed"
    options = st.StorageOptions.from_mapping({"config": {"secret_access_key": secret, "access_key_id": "AKIAX"}})
    store = st.open_storage(f"s3://{s3_bucket}/p", options)
    assert secret not in repr(options) and secret not in repr(store)
    with pytest.raises(st.StorageError) as err:
        store.read("missing")
    assert secret not in str(err.value)
    with pytest.raises(st.StorageError, match="unknown option"):
        st.StorageOptions.from_mapping({"password": secret})


# --------------------------------------------------------------------------- leases


def test_a_second_writer_is_refused_naming_the_holder(store):
    first = Lease(store, "arctic", heartbeat_s=1, stale_after_s=30).acquire()
    try:
        with pytest.raises(LeaseHeld, match=r"another run is writing this artifact \(host .*, pid \d+"):
            Lease(store, "arctic", heartbeat_s=1, stale_after_s=30).acquire()
    finally:
        first.release()
    assert store.stat("arctic/.lock") is None  # released
    Lease(store, "arctic", heartbeat_s=1, stale_after_s=30).acquire().release()


def test_renewal_is_a_compare_and_swap(store):
    lease = Lease(store, "", heartbeat_s=60, stale_after_s=180).acquire()
    try:
        before = lease.stamp
        assert lease.renew() and lease.stamp != before
        assert json.loads(store.read(".lock"))["renewals"] == 1
        store.put(".lock", b'{"host": "elsewhere", "pid": 1, "token": "theirs"}')  # taken over meanwhile
        assert not lease.renew() and lease.lost.is_set()
        with pytest.raises(LeaseLost, match="stopped writing"):
            lease.ensure_held()
    finally:
        lease.release()
    assert store.read(".lock").startswith(b'{"host": "elsewhere"')  # a lost lease deletes nothing


def foreign_lease(store, key=".lock", age_s: float = 0.0) -> None:
    """A lease of a run on another host that last renewed `age_s` ago."""
    body = {"host": "elsewhere", "pid": 1, "token": "theirs", "renewed_unix": time.time() - age_s, "renewals": 3}
    store.put(key, json.dumps(body).encode())


def later(seconds: float):
    return lambda: time.time() + seconds


def test_a_stale_lease_is_taken_over_and_a_fresh_one_is_not(store):
    foreign_lease(store)
    with pytest.raises(LeaseHeld, match="host elsewhere, pid 1"):
        Lease(store, heartbeat_s=1, stale_after_s=30).acquire()
    # 31 s later by the taker's clock (the store's last-modified time is as old): stale
    lease = Lease(store, heartbeat_s=1, stale_after_s=30, clock=later(31)).acquire()
    try:
        assert json.loads(store.read(".lock"))["token"] == lease.token
    finally:
        lease.release()


def test_the_heartbeat_keeps_a_lease(store):
    lease = Lease(store, heartbeat_s=0.2, stale_after_s=1.0).acquire()
    try:
        time.sleep(1.0)  # five heartbeats
        assert lease.renewals >= 2 and not lease.lost.is_set()
        body, _, age = lease.read_holder()
        assert body["token"] == lease.token and age < 1.0
    finally:
        lease.release()


class RacingStorage:
    """Two takers of one stale lease, forced to interleave: each reads the lease, then waits at a
    barrier until the other has read it too, so both hold the same ETag before either swaps.

    The swaps themselves then run one at a time (`atomic`): a real S3 server decides each
    conditional PUT atomically, which moto's in-process server does not guarantee between
    threads. What is tested is the protocol: two compare-and-swaps on one ETag, one wins."""

    def __init__(self, inner: st.Storage, takers: int, serialise: bool):
        self.inner, self.barrier = inner, threading.Barrier(takers, timeout=30)
        self.atomic = threading.Lock() if serialise else None
        self.swaps: list[str] = []
        self._reads = 0
        self._count = threading.Lock()

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def read_stamped(self, key):
        out = self.inner.read_stamped(key)
        with self._count:
            self._reads += 1
            racing = self._reads <= self.barrier.parties  # only the takers' first reads meet
        if racing:
            self.barrier.wait()
        return out

    def swap(self, key, data, expected):
        if self.atomic is None:
            return self.inner.swap(key, data, expected)
        with self.atomic:
            try:
                out = self.inner.swap(key, data, expected)
                self.swaps.append("won")
                return out
            except st.VersionMismatch:
                self.swaps.append("refused")
                raise


def test_two_takers_of_one_stale_lease_exactly_one_wins(store):
    foreign_lease(store)
    racing = RacingStorage(store, takers=2, serialise=isinstance(store, st.ObjectStorage))
    outcomes: list = [None, None]

    def take(i):
        lease = Lease(racing, heartbeat_s=5, stale_after_s=30, clock=later(100))  # both see it stale
        try:
            lease.acquire()
            outcomes[i] = lease
        except LeaseHeld as exc:
            outcomes[i] = exc

    threads = [threading.Thread(target=take, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    winners = [o for o in outcomes if isinstance(o, Lease)]
    losers = [o for o in outcomes if isinstance(o, LeaseHeld)]
    assert len(winners) == 1 and len(losers) == 1, outcomes
    assert "took this stale lease over first" in str(losers[0])
    assert json.loads(store.read(".lock"))["token"] == winners[0].token
    if racing.atomic is not None:
        assert sorted(racing.swaps[:2]) == ["refused", "won"]  # both swapped on one ETag
    winners[0].release()
