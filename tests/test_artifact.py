"""Artifact mechanics: completion records, provenance, the writer lock, the stage DAG."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest
from helpers import cameras, rot_bits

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


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (True, True),
        (False, False),
        (None, False),
        (1, True),
        (0, False),
        ("true", True),
        ("no", False),
        ("off", False),
        ("false", False),
        ("False", False),
        ("yes", True),
        ("ON", True),
        ("0", False),
    ],
)
def test_force_is_parsed_strictly(value, expected):
    assert RunContext({"force": value}).force is expected


@pytest.mark.parametrize("value", ["maybe", "nein", 2, 0.5, [1]])
def test_force_refuses_what_is_not_yes_or_no_naming_the_value(value):
    with pytest.raises(st.PipelineError, match=r"force=.*is not a yes/no value; use force=true or force=false") as err:
        _ = RunContext({"force": value}).force
    assert repr(value) in str(err.value)


def test_a_users_folder_is_never_adopted_nor_deleted(tmp_path):
    root = tmp_path / "segments"
    root.mkdir()
    (root / "holiday.mp4").write_bytes(b"mine")
    for force in (False, True):
        with pytest.raises(art.ArtifactError, match=r"holiday\.mp4.*not an artifact of this project"):
            art.open_or_create(root, "segment_store", 1, {"a": 1}, force=force)
    assert sorted(p.name for p in root.iterdir()) == ["holiday.mp4"]


def test_force_deletes_only_artifacts_of_a_known_schema(tmp_path):
    root = tmp_path / "segments"
    art.open_or_create(root, "someone_elses_tool", 3, {"a": 1})
    (root / "theirs.bin").write_bytes(b"x")
    with pytest.raises(art.ArtifactError, match="'someone_elses_tool', which this project does not write"):
        art.open_or_create(root, "segment_store", 1, {"a": 2}, force=True)
    assert (root / "theirs.bin").exists() and art.read_meta(root).schema == "someone_elses_tool"


def test_force_does_not_follow_a_symlinked_child(tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "precious.txt").write_text("keep")
    root = tmp_path / "artifact"
    art.open_or_create(root, "segment_store", 1, {"a": 1})
    (root / "link").symlink_to(outside, target_is_directory=True)
    (root / "filelink").symlink_to(outside / "precious.txt")
    art.open_or_create(root, "segment_store", 1, {"a": 2}, force=True)
    assert (outside / "precious.txt").read_text() == "keep"
    assert sorted(p.name for p in root.iterdir()) == [art.ARTIFACT_META]


class _Interrupted(Exception):
    pass


def test_an_interrupted_force_delete_is_never_half_done(tmp_path, monkeypatch):
    """Interrupted at each file operation in turn: the artifact is whole, or the next open finishes the delete."""
    real = {name: getattr(os, name) for name in ("rename", "replace", "unlink", "remove", "rmdir")}
    for k in range(200):
        root = tmp_path / f"a{k}"
        art.open_or_create(root, "segment_store", 1, {"a": 1})
        for rel in ("data.bin", "sub/x.bin", "sub/deeper/y.bin", "done/i.json"):
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            (root / rel).write_bytes(rel.encode())
        (root / art.LOCK_FILE).write_text("{}")  # the lock the writer holds is kept
        calls = {"n": 0}

        def counted(name):
            def op(*args, **kwargs):
                calls["n"] += 1
                if calls["n"] > k:
                    raise _Interrupted(name)
                return real[name](*args, **kwargs)

            return op

        for name in real:
            monkeypatch.setattr(os, name, counted(name))
        try:
            art.open_or_create(root, "segment_store", 1, {"a": 2}, force=True)
            interrupted = False
        except _Interrupted:
            interrupted = True
        finally:
            for name, fn in real.items():
                monkeypatch.setattr(os, name, fn)
        meta = art.read_meta(root)
        if meta is not None and meta.provenance == art.stable_hash({"a": 1}):
            assert interrupted
            assert (root / "sub/deeper/y.bin").read_bytes() == b"sub/deeper/y.bin"
            assert (root / "data.bin").exists() and (root / "done/i.json").exists()
            continue
        if meta is None:  # the delete was under way: the next run's open finishes it
            art.open_or_create(root, "segment_store", 1, {"a": 2})
        assert sorted(p.name for p in root.iterdir()) == [art.LOCK_FILE, art.ARTIFACT_META]
        if not interrupted:
            break
    else:
        pytest.fail("the delete never completed")


_CONTENDER = """
import json, os, sys, time
from cache_schema.artifact import ArtifactLock, LockHeld
root, log, start = sys.argv[1], sys.argv[2], float(sys.argv[3])
while time.time() < start:
    pass
try:
    lock = ArtifactLock(root).acquire()
except LockHeld:
    sys.exit(0)
entered = time.time()
time.sleep(0.3)
with open(log, "a") as fh:
    fh.write(json.dumps([entered, time.time(), os.getpid()]) + "\\n")
lock.release()
"""


def test_taking_over_a_stale_lock_admits_one_writer_at_a_time(tmp_path):
    """Several runs find the same stale lock (a dead pid here) at once: their holds never overlap."""
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    overlaps = []
    for trial in range(6):
        root = tmp_path / f"t{trial}"
        root.mkdir()
        (root / art.LOCK_FILE).write_text(json.dumps({"host": socket.gethostname(), "pid": int(dead.stdout)}))
        log = root / "holds.jsonl"
        start = time.time() + 1.5
        procs = [
            subprocess.Popen([sys.executable, "-c", _CONTENDER, str(root), str(log), str(start)], env=env)
            for _ in range(5)
        ]
        for p in procs:
            assert p.wait(timeout=600) == 0
        holds = sorted(json.loads(line) for line in log.read_text().splitlines())
        assert holds, "nobody took the stale lock"
        overlaps += [(a, b) for a, b in zip(holds, holds[1:], strict=False) if b[0] < a[1]]
    assert not overlaps, f"{len(overlaps)} overlapping holders"


def test_a_live_holder_on_this_host_keeps_its_lock_when_its_heartbeat_is_late(tmp_path):
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import time; from cache_schema.artifact import ArtifactLock; "
            f"l=ArtifactLock({str(tmp_path)!r}).acquire(); print('held', flush=True); time.sleep(600)",
        ],
        stdout=subprocess.PIPE,
        text=True,
        env=dict(os.environ, PYTHONPATH=os.getcwd()),
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        os.kill(holder.pid, signal.SIGSTOP)  # stopped: no heartbeat
        old = time.time() - 3600
        os.utime(tmp_path / art.LOCK_FILE, (old, old))
        with pytest.raises(art.LockHeld, match=f"pid {holder.pid}"):
            art.ArtifactLock(tmp_path, stale_after_s=60).acquire()
    finally:
        holder.kill()
        holder.wait()


def test_a_stale_bound_below_three_heartbeats_is_refused(tmp_path):
    with pytest.raises(art.ArtifactError, match="lock_stale_after_s=2 is below three heartbeats"):
        art.ArtifactLock(tmp_path, stale_after_s=2)


@pytest.mark.parametrize("garbage", [b"", b"\xff\xfe\x00garbage", b"[]", b'{"pid": "x"}', b'{"host": 3}', b"null"])
def test_garbage_lock_contents_are_taken_over_without_a_traceback(tmp_path, garbage, caplog):
    (tmp_path / art.LOCK_FILE).write_bytes(garbage)
    with caplog.at_level("WARNING"):
        lock = art.ArtifactLock(tmp_path).acquire()
    assert lock.holder()["pid"] == os.getpid() and "taking over stale lock" in caplog.text
    lock.release()
    assert not (tmp_path / art.LOCK_FILE).exists()


@pytest.mark.parametrize("body", [b"[]", b'"x"', b'{"schema": 1}', b"\xff\x00", b'{"schema": "s", "version": "v"}'])
def test_damaged_metadata_is_an_error_naming_the_file_and_force_repairs_it(tmp_path, body):
    root = tmp_path / "artifact"
    art.open_or_create(root, "segment_store", 1, {"a": 1})
    art.write_done(root, "item", "abc")
    (root / art.ARTIFACT_META).write_bytes(body)
    with pytest.raises(art.ArtifactError, match=r"artifact\.json: unreadable artifact metadata .*force=true"):
        art.read_meta(root)
    with pytest.raises(art.ArtifactError, match="force=true"):
        art.open_or_create(root, "segment_store", 1, {"a": 1})
    meta, created = art.open_or_create(root, "segment_store", 1, {"a": 1}, force=True)
    assert created and art.read_meta(root) == meta and art.read_done(root, "item") is None


def test_force_does_not_delete_a_folder_with_only_a_damaged_artifact_json(tmp_path):
    (tmp_path / art.ARTIFACT_META).write_text("[]")
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(art.ArtifactError, match="unreadable artifact metadata"):
        art.open_or_create(tmp_path, "segment_store", 1, {"a": 1}, force=True)
    assert (tmp_path / "notes.txt").exists()


# --------------------------------------------------------------------------- batched records (issue 12)


def _old_layout_record(root, item_id, checksum, info):
    """A one-item record exactly as schema-v1 stores wrote it (before batched records)."""
    body = {"item": item_id, "checksum": checksum, "info": info, "written_at": 1.0}
    body["record_sha256"] = art.stable_hash(body)
    path = root / "done" / art.item_filename(item_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(body, indent=1))


def test_a_payload_writes_one_record_and_old_one_item_records_are_still_read(tmp_path):
    from cache_schema import records

    art.write_done_many(tmp_path, [records.entry(f"ds/s|{t}", f"sum{t}", {"row": t}) for t in "abc"])
    _old_layout_record(tmp_path, "ds/old|a", "legacy", {"row": 9})
    files = sorted(p.name for p in (tmp_path / "done").glob("*.json"))
    assert len(files) == 2  # one for the payload of three, one old one-item record
    assert art.read_done(tmp_path, "ds/s|b")["checksum"] == "sumb"
    assert art.read_done(tmp_path, "ds/old|a")["info"] == {"row": 9}
    assert art.list_done(tmp_path) == ["ds/old|a", "ds/s|a", "ds/s|b", "ds/s|c"]

    # Dropping one item of a batch keeps the others (its record is rewritten without it).
    art.remove_done(tmp_path, "ds/s|b")
    assert art.read_done(tmp_path, "ds/s|b") is None
    assert [art.read_done(tmp_path, f"ds/s|{t}")["checksum"] for t in "ac"] == ["suma", "sumc"]
    assert art.list_done(tmp_path) == ["ds/old|a", "ds/s|a", "ds/s|c"]

    # A tampered batch record vouches for none of its items; validate lists it as damaged.
    batch = next(p for p in (tmp_path / "done").glob("*.json") if "+" in p.name)
    batch.write_text(batch.read_text().replace("suma", "sumx"))
    assert art.read_done(tmp_path, "ds/s|a") is None and art.read_done(tmp_path, "ds/s|c") is None
    assert records.damaged_record_files(tmp_path) == [batch.name]
    # ... and one copied under another name neither
    renamed = tmp_path / "done" / "ds%2Fs|z.json"
    art.write_done_many(tmp_path, [records.entry("ds/s|y", "1"), records.entry("ds/s|w", "2")])
    good = next(p for p in (tmp_path / "done").glob("ds%2Fs|w+1~*.json"))
    good.rename(renamed)
    assert art.read_done(tmp_path, "ds/s|w") is None


def test_the_completion_index_follows_the_record_files(tmp_path):
    from cache_schema import records

    for start in range(0, 40, 8):
        art.write_done_many(
            tmp_path, [records.entry(f"seg{i:03d}|t", str(i), {"row": i}) for i in range(start, start + 8)]
        )
    index = records.CompletionIndex.load(tmp_path)
    assert len(index) == 40 and (tmp_path / "done" / records.INDEX_FILE).exists()
    rows = index.positions(["seg005|t", "nope", "seg039|t"])
    assert rows[1] == -1 and index.record(int(rows[0]))["info"] == {"row": 5} and index.find("seg039|t") == rows[2]
    # a record file deleted behind the index's back: its items leave the index on the next load
    victim = next(p for p in (tmp_path / "done").glob("seg008*"))
    victim.unlink()
    assert len(records.CompletionIndex.load(tmp_path)) == 32
    # a damaged index is rebuilt from the records
    (tmp_path / "done" / records.INDEX_FILE).write_bytes(b"not parquet")
    again = records.CompletionIndex.load(tmp_path)
    assert sorted(again.table.column("item").to_pylist()) == [f"seg{i:03d}|t" for i in range(40) if not 8 <= i < 16]


def test_status_trusts_stamped_files_by_stat_and_resume_verifies_in_full_only_when_they_changed(tmp_path):
    from cache_schema import records

    data = tmp_path / "art" / "data"
    calls = []

    class Toy(st.ItemizedStage):
        name = "toy"

        def plan(self, ctx):
            items = [st.WorkItem(f"i{k}", {"k": k}) for k in range(4)]
            return st.Plan(tmp_path / "art", st.ArtifactSchema("toy", 1), {"p": 1}, items)

        def fresh(self, plan, item, record):  # the #13 hook: input unchanged
            return item.item_id != "i3"

        def verify(self, plan, item, record):
            calls.append(item.item_id)
            return (data / item.item_id).read_text() == record["checksum"]

    stage = Toy()
    plan = stage.plan(None)
    art.open_or_create(plan.root, "toy", 1, plan.provenance_inputs)
    data.mkdir()
    entries = []
    for k in range(4):
        (data / f"i{k}").write_text(f"v{k}")
        entries.append(records.entry(f"i{k}", f"v{k}", {}, [records.stamp(plan.root, data / f"i{k}")]))
    art.write_done_many(plan.root, entries)
    rows, trusted, stamped = stage._cheap_check(plan)
    assert trusted.tolist() == [True, True, True, False] and stamped.all() and calls == []
    (data / "i1").write_text("v1")  # same bytes, new mtime: the full check runs and passes
    (data / "i2").write_text("XX")  # changed: verified in full, fails, redone
    for name in ("i1", "i2"):  # a later mtime whatever the clock's granularity
        os.utime(data / name, ns=(time.time_ns(), (data / name).stat().st_mtime_ns + 10**9))
    todo = stage._todo(plan)
    assert [t.item_id for t in todo] == ["i2", "i3"] and sorted(calls) == ["i1", "i2"]
    assert art.read_done(plan.root, "i2") is None and art.read_done(plan.root, "i0") is not None


def test_run_records_of_two_hosts_in_the_same_second_never_collide(tmp_path, monkeypatch):
    monkeypatch.setattr(art.time, "time", lambda: 1_800_000_000.25)
    paths = []
    for host in ("node-a", "node-b", "node-b"):
        monkeypatch.setattr(art.socket, "gethostname", lambda h=host: h)
        paths.append(art.write_run_record(tmp_path, {"host": host}))
    assert len({p.name for p in paths}) == 3
    assert "node-a" in paths[0].name and paths[0].name.startswith("20270115-")
    assert sorted(r["host"] for r in art.read_run_records(tmp_path)) == ["node-a", "node-b", "node-b"]


def test_a_missing_feature_shard_is_an_error_never_zeros(tmp_path):
    import numpy as np

    from cache_schema import features as feat
    from cache_schema.integrity import MissingShard
    from cache_schema.shards import ShardReader

    cache = feat.FeatureCache(tmp_path)
    cache.create_arrays({"2x2x3": 2}, ["L1_s0"], 4, "float16")
    for row in range(2):
        cache.write("2x2x3", "L1_s0", row, np.full((4, 2, 2, 3), 0.0 if row else 1.5, np.float16))
    np.testing.assert_array_equal(cache.read("2x2x3", "L1_s0", 1), 0.0)  # real zeros are stored
    shard = cache.shard_path("2x2x3", "L1_s0", 1)
    shard.unlink()
    with pytest.raises(MissingShard, match=r"shard of row 1 of 2x2x3/L1_s0 is missing.*stage=extract") as exc:
        cache.read("2x2x3", "L1_s0", 1)
    assert str(shard) in str(exc.value)
    reader = ShardReader(cache, "2x2x3", "L1_s0")
    out = np.empty((2, 4, 2, 3), np.float16)
    reader.read_into(0, out)
    assert (out == 1.5).all()
    with pytest.raises(MissingShard, match=str(shard)):
        reader.read_into(1, out)


def test_merged_tables_are_checked_cheaply_on_open_and_fully_by_validate(tmp_path):

    import pyarrow as pa

    from cache_schema import integrity, tables

    root = tmp_path / "segments"
    art.open_or_create(root, "segment_store", 1, {"p": 1})
    cams = cameras([f"d/s/{i:06d}" for i in range(50)], split="train")
    tables.write_table(cams, root / "cameras.parquet")
    tables.write_table(pa.table({"x": [1, 2, 3]}), root / "hands.parquet")
    recorded = integrity.record_tables(root, "python -m pipeline run stage=decode")
    assert sorted(recorded) == ["cameras.parquet", "hands.parquet"] and len(recorded["hands.parquet"]["sha256"]) == 64
    assert tables.read_cameras(root / "cameras.parquet").num_rows == 50
    assert integrity.table_problems(root, full=True) == []

    # Bit rot (bytes flipped, size and mtime kept): only the full check sees it.
    rot_bits(root / "hands.parquet", 3, seed=0)
    assert integrity.table_problems(root, full=False) == []
    problems = integrity.table_problems(root, full=True)
    assert len(problems) == 1 and problems[0].startswith("hands.parquet: its SHA-256 differs")

    # A table rewritten behind the artifact's back is refused on open, naming it and the repair.
    tables.write_table(cams.slice(0, 10), root / "cameras.parquet")
    with pytest.raises(integrity.ChangedTable, match=r"cameras.parquet: changed since.*stage=decode"):
        tables.read_cameras(root / "cameras.parquet")


def test_a_copied_table_is_settled_by_its_checksum_once_and_restamped(tmp_path):
    """A run tree copied with `cp -r` (or synced from a bucket): new mtimes, same bytes. The
    recorded SHA-256 settles it once and the table is re-stamped; the same size with other bytes
    is still refused, naming the rebuild."""
    import os

    import pyarrow as pa

    from cache_schema import integrity, tables

    root = tmp_path / "segments"
    art.open_or_create(root, "segment_store", 1, {"p": 1})
    tables.write_table(pa.table({"x": [1, 2, 3]}), root / "hands.parquet")
    integrity.record_tables(root, "python -m pipeline run stage=decode")
    before = art.read_meta(root).extra["tables"]["hands.parquet"]
    st = os.stat(root / "hands.parquet")
    os.utime(root / "hands.parquet", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))  # what a copy does
    integrity.check_table(root / "hands.parquet")  # accepted: the checksum matches
    after = art.read_meta(root).extra["tables"]["hands.parquet"]
    assert after["mtime_ns"] == st.st_mtime_ns + 10**9 and after["sha256"] == before["sha256"]
    assert integrity.table_problems(root, full=True) == []

    rot_bits(root / "hands.parquet", 3, seed=1)  # same size, other bytes
    os.utime(root / "hands.parquet", ns=(st.st_atime_ns, st.st_mtime_ns + 2 * 10**9))
    with pytest.raises(integrity.ChangedTable, match=r"hands.parquet: changed since.*stage=decode"):
        integrity.check_table(root / "hands.parquet")
