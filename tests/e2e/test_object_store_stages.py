"""The stages on an object-store root (moto's S3 server on 127.0.0.1, tests/s3server.py): the demo's
`stage=all` (fine-tuning off, up to evaluate) with `paths.root=s3://…` writes, byte for byte, the
segments, features, tables, decoder weights, predictions and metrics of the same run on a local
folder (and so does `az://` on Azurite); a worker killed in extract between a shard's upload and its
record loses nothing and never shows a partial shard under its final key, and train_decoder killed
after a checkpoint resumes from the bucket to the uninterrupted run's weights; status and validate
on the store name a deleted shard object and a replaced one (same size, other bytes).

Each CLI run here starts a private Ray (`ray.address=null`): its workers inherit the driver's
environment, the loopback endpoint and the test's dummy credentials included. The session's shared
Ray head may have been started before the S3 fixture set them, and the pipeline forwards only the
endpoint (never credentials) to workers of a cluster it joins.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from emulators import GCS_LACKS
from helpers import REDUCED_DEMO, REPO, assert_same_run_bytes, ok, run_cli
from helpers import run_tree_files as files

from cache_schema import features as feat
from cache_schema import sharding
from cache_schema.storage import location, storage_for

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

TAP = "L15_s7"  # the demo's tap (conf/backbone/tiny.yaml)
SIZE = REDUCED_DEMO
DEMO = [
    "experiment=demo",
    "finetune.enabled=false",
    "ray.address=null",
    "extract.shard_segments=1",  # one shard object per segment: one to delete, another to replace
    "decoder.train.checkpoint_every=5",  # a checkpoint to kill train_decoder after (the second test)
    *SIZE,
]


def cli(*args, cwd, timeout=1800):
    result = run_cli(*args, cwd=cwd, timeout=timeout)
    return result


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    """The demo on a local folder, every stage and the overlay targets: the bytes both tests below
    compare the bucket's with (run once; neither test writes into it)."""
    base = tmp_path_factory.mktemp("local-demo")
    root = base / "local"
    ok(cli("run", *DEMO, f"paths.root={root}", cwd=base))
    ok(cli("run", "stage=render", *DEMO, f"paths.root={root}", cwd=base))  # stage=all skips it without fine-tuning
    return root


def test_the_demo_on_a_bucket_writes_the_bytes_of_a_local_run(s3_bucket, local, tmp_path):
    remote = location(f"s3://{s3_bucket}/runs/demo")
    out = ok(cli("run", *DEMO, f"paths.root={remote}", cwd=tmp_path))
    assert "evaluate:" in out and "export: model bundle" in out
    ok(cli("run", "stage=render", *DEMO, f"paths.root={remote}", cwd=tmp_path))

    here, there = files(local), files(remote)
    assert_same_run_bytes(here, there)
    for key in (
        f"features/{feat.INDEX}",
        f"features/{feat.PROMPT}",
        "segments/cameras.parquet",
        "segments/hands.parquet",
        f"predictions/{TAP}/hands.parquet",
        f"evaluation/{TAP}/metrics.json",
        f"decoders/{TAP}/checkpoints/latest",
        f"model/{TAP}/bundle.json",
        f"model/{TAP}/decoder.safetensors",
        "targets/skeleton/index.parquet",
        "targets/mesh/index.parquet",
    ):
        assert key in there, key
    assert any(k.startswith("features/features.zarr/") and "/c/" in k for k in there)
    assert any(k.startswith("targets/skeleton/frames.zarr/") and "/c/" in k for k in there)
    metrics = json.loads(there[f"evaluation/{TAP}/metrics.json"])
    assert metrics["tp"] + metrics["fn"] > 0
    for name in ("segments", "targets", "features", f"predictions/{TAP}"):
        a, b = json.loads(here[f"{name}/artifact.json"]), json.loads(there[f"{name}/artifact.json"])
        assert a["provenance"] == b["provenance"], name  # provenance holds no location
        for rel, stamp in b["extra"].get("tables", {}).items():
            assert stamp["sha256"] == a["extra"]["tables"][rel]["sha256"] and "version" in stamp, rel

    status = ok(cli("status", *DEMO, f"paths.root={remote}", cwd=tmp_path))
    for stage in ("decode", "extract", "train_decoder", "predict", "evaluate"):
        assert any(line.startswith(stage) and " complete" in line for line in status.splitlines()), status
    assert "secret" not in status.lower() and "testing" not in status  # the dummy credentials
    ok(cli("run", "stage=validate", *DEMO, f"paths.root={remote}", cwd=tmp_path))

    # infer: a clip (and its intrinsics sidecar) on the bucket, the bundle there, the outputs there
    clips = tmp_path / "clips"
    made = subprocess.run(
        [sys.executable, "-m", "vidihand.sources.clips", str(clips)],
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert made.returncode == 0, made.stderr
    bucket = storage_for(f"s3://{s3_bucket}")
    for name in ("clip_00.mp4", "clip_00.json"):
        bucket.put_file(f"inputs/{name}", clips / name)
    ok(
        cli(
            "run",
            "stage=infer",
            f"infer.inputs=[{clips / 'clip_00.mp4'}]",
            f"infer.model={local}/model/{TAP}",
            f"infer.output={tmp_path / 'infer'}",
            *DEMO,
            f"paths.root={local}",
            cwd=tmp_path,
        )
    )
    ok(
        cli(
            "run",
            "stage=infer",
            f"infer.inputs=[s3://{s3_bucket}/inputs/clip_00.mp4]",
            f"infer.model={remote}/model/{TAP}",
            f"infer.output=s3://{s3_bucket}/infer",
            *DEMO,
            f"paths.root={remote}",
            cwd=tmp_path,
        )
    )
    mine = pq.read_table(tmp_path / "infer" / "clip_00" / "hands.parquet")
    theirs = pq.read_table(pa.BufferReader(bucket.read("infer/clip_00/hands.parquet")))
    assert theirs.replace_schema_metadata(None).equals(mine.replace_schema_metadata(None))
    assert json.loads(theirs.schema.metadata[b"vidihand"])["path"] == f"s3://{s3_bucket}/inputs/clip_00.mp4"
    a = json.loads((tmp_path / "infer" / "clip_00" / "summary.json").read_text())
    b = json.loads(bucket.read("infer/clip_00/summary.json"))
    assert b["intrinsics_source"] == "sidecar" and {**a, "seconds": 0, "path": 0} == {**b, "seconds": 0, "path": 0}
    assert bucket.stat("infer/clip_00/overlay.mp4").size > 0

    # A shard object deleted, another replaced by other bytes of the same size: status names the
    # first (its stamp's object is gone), validate names both, and a rerun of extract repairs them.
    store = storage_for(remote / "features")
    shards = sorted(k for k in store.list("features.zarr") if "/c/" in k)
    assert len(shards) >= 2
    lost, replaced = shards[0], shards[-1]
    store.delete(lost)
    data = store.read(replaced)
    store.put(replaced, data[:100] + bytes([data[100] ^ 0xFF]) + data[101:])
    status = cli("status", *DEMO, f"paths.root={remote}", cwd=tmp_path).stdout
    assert any(line.startswith("extract") and "partial 2 of 4" in line for line in status.splitlines()), status
    checked = cli("run", "stage=validate", *DEMO, f"paths.root={remote}", cwd=tmp_path)
    assert checked.returncode == 1, checked.stdout + checked.stderr
    index = pq.read_table(pa.BufferReader(there["features/index.parquet"])).to_pylist()
    segment_of = {r["row"]: r["segment_id"] for r in index}
    for key in (lost, replaced):
        row = int(key.split("/c/")[1].split("/")[0])
        assert f"CORRUPT {segment_of[row]}|{TAP} — repair: python -m pipeline run stage=extract" in checked.stdout
    assert "extract: 2 of 4 item(s) verified, 2 corrupt" in checked.stdout, checked.stdout
    ok(cli("run", "stage=extract", *DEMO, f"paths.root={remote}", cwd=tmp_path))
    again = files(remote)
    assert again[f"features/{lost}"] == here[f"features/{lost}"]
    assert again[f"features/{replaced}"] == here[f"features/{replaced}"]


@pytest.mark.parametrize("scheme", ["gs", "az"])
def test_the_demo_on_the_other_stores_writes_the_bytes_of_a_local_run(scheme, local, request, tmp_path):
    """The same run on the other two stores' own servers (tests/emulators.py), against the same
    local tree: `az://` on Azurite; `gs://` skipped with its reason (fake-gcs-server cannot take
    obstore's writes; its read side is tested in tests/test_storage_contract.py and
    tests/test_object_store_inputs.py). The CLI's private Ray workers inherit the emulator's
    environment."""
    if scheme == "gs":
        pytest.skip(GCS_LACKS)
    container = request.getfixturevalue("az_container")
    remote = f"az://{container}/runs/demo"
    out = ok(cli("run", *DEMO, f"paths.root={remote}", cwd=tmp_path))
    assert "evaluate:" in out and "export: model bundle" in out
    ok(cli("run", "stage=render", *DEMO, f"paths.root={remote}", cwd=tmp_path))
    here, there = files(local), files(remote)
    assert_same_run_bytes(here, there)
    assert any(k.startswith("features/features.zarr/") and "/c/" in k for k in there)
    assert f"evaluation/{TAP}/metrics.json" in there and f"model/{TAP}/decoder.safetensors" in there


def test_kills_in_extract_and_train_decoder_on_the_bucket_lose_nothing_and_no_partial_shard_shows(
    s3_bucket, local, tmp_path
):
    remote = location(f"s3://{s3_bucket}/runs/demo-killed")

    # Every shard object that ever appears under its final key is whole: its index reads back with
    # a good crc32c and points inside the object (a watcher polls the bucket while extract runs).
    seen: dict[str, bool] = {}
    stop = threading.Event()
    features = remote / "features"

    def watch() -> None:
        store = storage_for(features)
        while not stop.wait(0.1):
            try:
                keys = [k for k in store.list("features.zarr") if "/c/" in k]
            except Exception:
                continue
            for key in keys:
                if key in seen:
                    continue
                array = key.split("/c/")[0]
                try:
                    meta = json.loads(store.read(f"{array}/zarr.json"))
                    layout = sharding.ShardLayout.from_metadata(meta, key)
                    sharding.read_index(sharding.open_source(features / key), layout, key)
                    seen[key] = True
                except FileNotFoundError:
                    continue
                except OSError:
                    seen[key] = False

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        ok(cli("run", *DEMO, "stop_after=decode", f"paths.root={remote}", cwd=tmp_path))
        killed = cli(  # the worker of one segment dies after its shard's upload, before its record
            "run", "stage=extract", *DEMO, "+faults.crash_after_data=seq_0001", f"paths.root={remote}", cwd=tmp_path
        )
        assert killed.returncode == 1, killed.stdout[-2000:] + killed.stderr[-2000:]
        assert "1 of 4 item(s) failed" in killed.stdout + killed.stderr, killed.stdout[-2000:]
        ok(cli("run", "stage=extract", *DEMO, f"paths.root={remote}", cwd=tmp_path))
    finally:
        stop.set()
        watcher.join(timeout=30)
    assert seen and all(seen.values()), seen
    here, there = files(local), files(remote)
    keys = sorted(k for k in here if k.startswith("features/") and not k.endswith("artifact.json"))
    assert keys and all(there.get(k) == here[k] for k in keys)

    # train_decoder killed after its step-5 checkpoint went to the bucket: the rerun resumes from it
    # and ends with the weights of the uninterrupted local run
    killed = cli("run", "stage=train_decoder", *DEMO, "+faults.crash_at_step=5", f"paths.root={remote}", cwd=tmp_path)
    assert killed.returncode == 1 and "step 5" in killed.stderr, killed.stdout[-2000:] + killed.stderr[-2000:]
    assert storage_for(remote).read(f"decoders/{TAP}/checkpoints/latest") == b"step_0000005"
    ok(cli("run", "stage=train_decoder", *DEMO, f"paths.root={remote}", cwd=tmp_path))
    weights = f"decoders/{TAP}/checkpoints/step_0000010/model.safetensors"
    assert files(remote)[weights] == here[weights]
