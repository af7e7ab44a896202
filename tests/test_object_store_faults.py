"""Faults of an object store, through the CLI (moto's S3 server on 127.0.0.1, behind
tests/s3server.py's `EndpointProxy` where a test needs requests to fail on cue):

- a root whose bucket is missing, whose access is denied or whose endpoint does not answer is
  refused by name before any stage runs (exit 2, nothing written), after bounded retries;
- mid-stage, an item whose requests are denied or dropped fails by name while the others
  complete (exit 1); the rerun does only those items;
- `storage.client` overrides the environment's endpoint, on the driver and on its Ray workers, and
  refuses credentials (they would land in Hydra's log folder).
"""

from __future__ import annotations

import json
import time
import uuid

import pytest
from helpers import REDUCED_DEMO, ok, run_cli
from s3server import EndpointProxy

from cache_schema import artifact as art
from cache_schema.storage import location, storage_for

pytestmark = pytest.mark.slow

DECODE = ["run", "stage=decode", "experiment=demo", "finetune.enabled=false", *REDUCED_DEMO]
FAST_FAILING = ["storage.client.max_retries=1", "storage.client.retry_timeout_s=3"]


@pytest.fixture
def faulty(s3_server, s3_bucket, monkeypatch):
    """The proxy in front of the test's server; the environment points at the proxy."""
    proxy = EndpointProxy(s3_server.endpoint)
    monkeypatch.setenv("AWS_ENDPOINT_URL", proxy.endpoint)
    yield proxy
    proxy.stop()


def closed_port() -> int:
    import socket

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    return port


def test_a_missing_bucket_denied_access_and_a_silent_endpoint_are_refused_before_any_work(s3_bucket, faulty, tmp_path):
    missing = f"vidihand-missing-{uuid.uuid4().hex[:8]}"
    result = run_cli(*DECODE, f"paths.root=s3://{missing}/runs/demo", cwd=tmp_path)
    assert result.returncode == 2, result.stdout + result.stderr
    assert f"paths.root=s3://{missing}/runs/demo" in result.stderr
    assert f"s3://{missing}: the bucket does not exist" in result.stderr and "nothing was run" in result.stderr
    assert "Traceback" not in result.stderr

    faulty.deny = [f"/{s3_bucket}"]
    for command in (DECODE, ["status", "experiment=demo"]):
        result = run_cli(*command, f"paths.root=s3://{s3_bucket}/runs/demo", cwd=tmp_path)
        assert result.returncode == 2, result.stdout + result.stderr
        assert "access denied while trying to list" in result.stderr and "AWS_ACCESS_KEY_ID" in result.stderr
    faulty.deny = []
    assert not storage_for(f"s3://{s3_bucket}").list()  # nothing was written

    silent = f"http://127.0.0.1:{closed_port()}"
    started = time.monotonic()
    result = run_cli(
        *DECODE, *FAST_FAILING, f"paths.root=s3://{s3_bucket}/runs/demo", cwd=tmp_path, env={"AWS_ENDPOINT_URL": silent}
    )
    assert result.returncode == 2, result.stdout + result.stderr
    assert "the endpoint did not answer while trying to list (retried with backoff)" in result.stderr
    assert time.monotonic() - started < 120  # bounded retries (a hang guard, not a timing)


def test_credentials_in_paths_storage_are_refused(tmp_path):
    result = run_cli(
        *DECODE, f"paths.root={tmp_path}/run", "+storage.client.config.secret_access_key=s3cr3t", cwd=tmp_path
    )
    assert result.returncode == 2 and "would put credentials in the config" in result.stderr
    assert "s3cr3t" not in result.stdout + result.stderr
    logged = list((tmp_path / "run" / "logs").rglob("*.yaml"))
    assert logged and not any("s3cr3t" in p.read_text() for p in logged)  # Hydra's copy is redacted
    assert any("<redacted>" in p.read_text() for p in logged)


@pytest.mark.e2e  # two decode runs on a private Ray (about a minute): the e2e tier, which CI runs
def test_denied_and_dropped_items_fail_by_name_the_others_complete_and_a_rerun_does_only_them(
    s3_server, s3_bucket, faulty, tmp_path
):
    """Mid-stage, requests of one item are denied (403) and another's are dropped (no answer):
    those two fail with the layer's named errors, the other two complete, exit 1. The endpoint
    comes from `storage.client.config.endpoint` while the environment names a dead one, so the
    private Ray's workers open the store with the driver's explicit options too."""
    root = f"s3://{s3_bucket}/runs/demo"
    args = [
        *DECODE,
        *FAST_FAILING,
        f"paths.root={root}",
        "ray.address=null",  # a private Ray: its workers inherit this environment
        f"storage.client.config.endpoint={faulty.endpoint}",
        "storage.client.allow_http=true",
    ]
    dead = {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{closed_port()}"}
    faulty.deny, faulty.drop = ["seq_0001"], ["seq_0002"]  # the item ids in their keys (items/, done/)
    failed = run_cli(*args, cwd=tmp_path, env=dead)
    assert failed.returncode == 1, failed.stdout[-2000:] + failed.stderr[-2000:]
    assert faulty.failed["deny"] and faulty.failed["drop"]
    segments = location(root) / "segments"
    report = {f["item"]: f["error"] for f in json.loads((segments / art.FAILURES_FILE).read_text())}
    assert sorted(report) == ["synthetic/seq_0001:000000", "synthetic/seq_0002:000000"]
    assert (
        report["synthetic/seq_0001:000000"].startswith("AccessDenied: ")
        and "access denied while trying to" in report["synthetic/seq_0001:000000"]
    )
    assert (
        report["synthetic/seq_0002:000000"].startswith("Unreachable: ")
        and "did not answer" in report["synthetic/seq_0002:000000"]
    )
    assert all("Traceback" not in e and "Debug source" not in e for e in report.values())  # one line each
    assert "synthetic/seq_0001:000000: AccessDenied" in failed.stderr
    assert sorted(art.list_done(str(segments))) == ["synthetic/seq_0000:000000", "synthetic/seq_0003:000000"]

    faulty.deny, faulty.drop = [], []
    rerun = run_cli(*args, cwd=tmp_path, env=dead)
    ok(rerun)
    record = art.read_run_records(str(segments))[-1]
    assert record["ran"] == 2 and record["skipped"] == 2
    assert sorted(m["item"] for m in record["manifests"]) == sorted(report)
    assert len(art.list_done(str(segments))) == 4
