"""Artifact mechanics: completion records, provenance, the writer lock, the stage DAG."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time

import pytest

from cache_schema import artifact as art
from pipeline import stage as st
from pipeline.context import RunContext


def test_completion_record_round_trip_and_tamper_detection(tmp_path):
    art.write_done(tmp_path, "ds/seq:000000", "abc", {"rows": [1, 2]})
    record = art.read_done(tmp_path, "ds/seq:000000")
    assert record["checksum"] == "abc" and record["info"] == {"rows": [1, 2]}
    path = tmp_path / "done" / art.item_filename("ds/seq:000000")
    body = json.loads(path.read_text())
    body["checksum"] = "forged"
    path.write_text(json.dumps(body))
    assert art.read_done(tmp_path, "ds/seq:000000") is None
    path.write_text(path.read_text()[:20])  # torn write
    assert art.read_done(tmp_path, "ds/seq:000000") is None
    assert art.list_done(tmp_path) == []


def test_item_filenames_are_flat_and_distinct():
    names = {art.item_filename(i) for i in ("a/b:1", "a%2Fb:1", "a_b:1")}
    assert len(names) == 3 and all("/" not in n for n in names)


def test_provenance_mismatch_names_both_hashes_and_force_rebuilds(tmp_path):
    root = tmp_path / "artifact"
    art.open_or_create(root, "thing", 1, {"a": 1, "nested": {"b": 2}})
    (root / "data.bin").write_bytes(b"x")
    with pytest.raises(art.ProvenanceMismatch) as err:
        art.open_or_create(root, "thing", 1, {"a": 1, "nested": {"b": 3}})
    old, new = art.stable_hash({"a": 1, "nested": {"b": 2}}), art.stable_hash({"a": 1, "nested": {"b": 3}})
    assert old[:16] in str(err.value) and new[:16] in str(err.value)
    assert "nested.b: 2 -> 3" in str(err.value)
    meta, created = art.open_or_create(root, "thing", 1, {"a": 1, "nested": {"b": 3}}, force=True)
    assert created and meta.provenance == new and not (root / "data.bin").exists()
    with pytest.raises(art.ArtifactError, match="holds a thing v1 artifact"):
        art.open_or_create(root, "other", 1, {"a": 1, "nested": {"b": 3}})


def test_lock_refuses_a_second_writer_and_names_the_holder(tmp_path):
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys,time; from cache_schema.artifact import ArtifactLock; "
            f"l=ArtifactLock({str(tmp_path)!r}).acquire(); print('held', flush=True); time.sleep(60)",
        ],
        stdout=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONPATH=os.getcwd()),
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(art.LockHeld) as err:
            art.ArtifactLock(tmp_path).acquire()
        message = str(err.value)
        assert f"pid {holder.pid}" in message and socket.gethostname() in message and "started 20" in message
    finally:
        holder.kill()
        holder.wait()
    # The holder is gone (killed, lock file left behind): the lock is stale and taken over.
    assert (tmp_path / art.LOCK_FILE).exists()
    lock = art.ArtifactLock(tmp_path).acquire()
    assert lock.holder()["pid"] == os.getpid()
    lock.release()
    assert not (tmp_path / art.LOCK_FILE).exists()


def test_lock_with_an_old_heartbeat_from_another_host_is_stale(tmp_path, caplog):
    path = tmp_path / art.LOCK_FILE
    path.write_text(json.dumps({"host": "elsewhere", "pid": 1, "started": "then"}))
    with pytest.raises(art.LockHeld, match="host elsewhere, pid 1"):
        art.ArtifactLock(tmp_path, stale_after_s=60).acquire()
    old = time.time() - 3600
    os.utime(path, (old, old))
    with caplog.at_level("WARNING"):
        lock = art.ArtifactLock(tmp_path, stale_after_s=60).acquire()
    assert "taking over stale lock" in caplog.text
    lock.release()


class _Fake(st.Stage):
    def __init__(self, name, upstream=(), state="missing"):
        self.name, self.upstream, self._state = name, upstream, state

    def status(self, ctx):
        return st.StageStatus(self._state, 1, 2)


def test_dag_order_and_missing_upstream_names_the_command(monkeypatch):
    monkeypatch.setattr(st, "REGISTRY", {})
    for stage in (_Fake("c", ("b",)), _Fake("a"), _Fake("b", ("a",), state="partial")):
        st.register(stage)
    assert [s.name for s in st.dag_order()] == ["a", "b", "c"]
    assert [s.name for s in st.dag_order(["b"])] == ["a", "b"]
    with pytest.raises(st.PipelineError) as err:
        st.check_upstream(st.REGISTRY["c"], RunContext({}))
    assert "python -m pipeline run stage=b" in str(err.value) and "partial 1 of 2" in str(err.value)
    st.check_upstream(st.REGISTRY["c"], RunContext({"allow_partial_upstream": True}))
    with pytest.raises(st.PipelineError, match="known stages: all, c, a, b"):
        st.get_stage("zzz")


def test_artifact_metadata_refuses_values_that_are_not_plain_json(tmp_path):
    import pyarrow as pa

    table = pa.table({"segment_id": ["a"]})
    with pytest.raises(art.ArtifactError, match="not plain JSON"):
        art.open_or_create(tmp_path / "x", "demo", 1, {"k": 1}, {"index": table})
    assert not (tmp_path / "x" / art.ARTIFACT_META).exists()
    meta, created = art.open_or_create(tmp_path / "y", "demo", 1, {"k": 1}, {"grids": {"9x16x16": 2}})
    assert created and art.read_meta(tmp_path / "y").extra == {"grids": {"9x16x16": 2}}
