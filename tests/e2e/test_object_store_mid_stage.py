"""An object store failing mid-stage, through the CLI: moto's S3 server behind the `faulty` proxy
(tests/conftest.py), which denies or drops the requests of chosen items (the refusals before any
work are tests/test_object_store_faults.py's). Two decode runs on a private Ray, about a minute:
the e2e tier."""

from __future__ import annotations

import json

import pytest
from helpers import ok, run_cli
from test_object_store_faults import DECODE, FAST_FAILING, closed_port

from cache_schema import artifact as art
from cache_schema.storage import location

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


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
