"""The reduced demo's `stage=all` (fine-tuning off, up to evaluate) on the other two stores' own
servers (tests/emulators.py): `paths.root=az://…` on Azurite writes, byte for byte, the data files
of the same run on a local folder, as tests/e2e/test_object_store_stages.py checks for S3 on moto.
`gs://` is listed and skipped with its reason: fake-gcs-server cannot take obstore's writes.

The local run is made once for the module and shared by both parameters. Each CLI run starts a
private Ray (`ray.address=null`), whose workers inherit the emulator's environment."""

from __future__ import annotations

import json

import pytest
from emulators import GCS_LACKS
from helpers import REDUCED_DEMO, ok, run_cli
from helpers import run_tree_files as files

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

DEMO = ["experiment=demo", "finetune.enabled=false", "ray.address=null", *REDUCED_DEMO]


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("local") / "demo"
    ok(run_cli("run", *DEMO, f"paths.root={root}", cwd=root.parent, timeout=1800))
    return files(root)


@pytest.mark.parametrize("scheme", ["gs", "az"])
def test_the_demo_on_each_store_writes_the_bytes_of_a_local_run(scheme, local_run, request, tmp_path):
    if scheme == "gs":
        pytest.skip(GCS_LACKS)
    container = request.getfixturevalue("az_container")
    remote = f"az://{container}/runs/demo"
    out = ok(run_cli("run", *DEMO, f"paths.root={remote}", cwd=tmp_path, timeout=1800))
    assert "evaluate:" in out and "export: model bundle" in out
    there = files(remote)
    assert sorted(there) == sorted(local_run)
    differ = sorted(k for k in local_run if local_run[k] != there[k])
    # artifact.json records table stamps (mtimes on a disk, ETags on the store), a checkpoint's
    # state.json the time it was saved: compared below without those
    assert [k for k in differ if not k.endswith(("artifact.json", "state.json"))] == []
    for key in (k for k in differ if k.endswith("state.json")):
        assert {**json.loads(local_run[key]), "saved_at": 0} == {**json.loads(there[key]), "saved_at": 0}, key
    assert any(k.startswith("features/features.zarr/") and "/c/" in k for k in there)
    assert "evaluation/L15_s7/metrics.json" in there and "model/L15_s7/decoder.safetensors" in there
