"""Faults of an object store, through the CLI (moto's S3 server on 127.0.0.1, behind
tests/s3server.py's `EndpointProxy`, the `faulty` fixture of tests/conftest.py, where a test needs
requests to fail on cue):

- a root whose bucket is missing, whose access is denied or whose endpoint does not answer is
  refused by name before any stage runs (exit 2, nothing written), after bounded retries;
- mid-stage, an item whose requests are denied or dropped fails by name while the others
  complete (exit 1); the rerun does only those items (the e2e tier:
  tests/e2e/test_object_store_mid_stage.py);
- `storage.client` overrides the environment's endpoint, on the driver and on its Ray workers, and
  refuses credentials (they would land in Hydra's log folder).
"""

from __future__ import annotations

import time
import uuid

import pytest
from helpers import REDUCED_DEMO, run_cli

from cache_schema.storage import storage_for

pytestmark = pytest.mark.slow

DECODE = ["run", "stage=decode", "experiment=demo", "finetune.enabled=false", *REDUCED_DEMO]
FAST_FAILING = ["storage.client.max_retries=1", "storage.client.retry_timeout_s=3"]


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
