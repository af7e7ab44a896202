"""Session setup: the shared Ray head of CLI runs (tests/helpers.py), the shared run trees
(tests/trees.py), and the `slow` marker.

`make test-fast` runs `-m "not slow"`. A test is slow when it, or a fixture it uses, runs the
CLI in a subprocess, starts Ray or builds a shared run tree (tests/trees.py; it calls one of
SLOW_CALLS): found from the code itself, so a new CLI test is never mistaken for a unit test. A
unit test that is slow for another reason carries `@pytest.mark.slow` itself.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import shutdown_forkserver, shutdown_shared_ray

SLOW_CALLS = {"run_cli", "Cluster", "build_extracted"}  # build_extracted: tests/trees.py, through the CLI


def _calls_slow(func, module, seen: set) -> bool:
    """Whether `func` calls one of SLOW_CALLS, directly or through functions of the test module."""
    code = getattr(func, "__code__", None)
    if code is None or code in seen:
        return False
    seen.add(code)
    names = set(code.co_names) | {n for c in code.co_consts if hasattr(c, "co_names") for n in c.co_names}
    if SLOW_CALLS & names:
        return True
    local = [getattr(module, n) for n in names if callable(getattr(module, n, None))]
    return any(_calls_slow(f, module, seen) for f in local if getattr(f, "__module__", None) == module.__name__)


# The files that take longest (`make test-durations`), run first: `make test`'s two xdist workers
# take whole files in collection order (two each to start with), so starting with the long ones
# leaves short files to even out the end instead of one worker finishing a long file alone. Order
# only, never selection. The e2e tier's files (tests/e2e/) first, then make test's; the tree's
# users (tests/trees.py) are spread so the second worker rarely waits for its build.
LONGEST_FIRST = [
    "test_experiment_e2e.py",
    "test_sweep.py",
    "test_object_store_stages.py",
    "test_end_to_end.py",
    "test_object_store_cluster.py",
    "test_object_store_finetune.py",
    "test_lost_node.py",
    "test_lost_node_training.py",
    "test_ray_job_submit.py",
    "test_finetune_stage.py",
    "test_object_store_mid_stage.py",
    "test_train_decoder_stage.py",
    "test_infer.py",
    "test_extract_stage.py",
    "test_decode_stage.py",
    "test_encode_stage.py",
    "test_render_stage.py",
    "test_cluster.py",
    "test_runtime.py",
    "test_evaluate_stage.py",
    "test_global_batch.py",
]


def _file_rank(item) -> int:
    name = item.path.name
    return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)


E2E_DIR = Path(__file__).resolve().parent / "e2e"


def pytest_collection_modifyitems(config, items):
    # The e2e tier is a folder and a marker, and they agree: `make test` selects by the marker,
    # `make test-e2e` collects only tests/e2e/.
    misplaced = [i.nodeid for i in items if (E2E_DIR in i.path.parents) != bool(i.get_closest_marker("e2e"))]
    if misplaced:
        raise pytest.UsageError(
            "an e2e test belongs in tests/e2e/ and every test there is marked e2e: " + ", ".join(misplaced)
        )
    items.sort(key=_file_rank)  # stable: a file's tests keep their order
    for item in items:
        if item.get_closest_marker("slow"):
            continue
        seen: set = set()
        funcs = [getattr(item, "function", None)]
        info = getattr(item, "_fixtureinfo", None)
        for defs in info.name2fixturedefs.values() if info else ():
            funcs += [d.func for d in defs]
        if any(_calls_slow(f, item.module, seen) for f in funcs):
            item.add_marker(pytest.mark.slow)


def pytest_sessionfinish(session, exitstatus):
    shutdown_forkserver()
    shutdown_shared_ray()


# --------------------------------------------------------------------------- shared run trees


@pytest.fixture(scope="session")
def extracted_tree(request, tmp_path_factory):
    """decode→extract of tests/trees.py's TREE, built once per session (shared by the xdist
    workers): read it, or take `trees.copy_tree(extracted_tree, tmp_path)` to write."""
    from trees import build_extracted, session_folder, shared_tree

    return shared_tree(session_folder(request.config, tmp_path_factory) / "trees", "extracted", build_extracted)


# --------------------------------------------------------------------------- the loopback S3 server


@pytest.fixture(scope="session")
def s3_server():
    """moto's S3 server on 127.0.0.1 (tests/s3server.py), started by the first test that asks
    for it and stopped at the end of the session."""
    from s3server import start_server

    server = start_server()
    yield server
    server.stop()


@pytest.fixture
def s3_bucket(s3_server, monkeypatch):
    """A fresh bucket, with the standard environment variables pointing at the server."""
    for key, value in s3_server.env().items():
        monkeypatch.setenv(key, value)
    return s3_server.new_bucket()


@pytest.fixture
def faulty(s3_server, s3_bucket, monkeypatch):
    """An `EndpointProxy` (tests/s3server.py) in front of the test's server, which denies or drops
    the requests of chosen items; the environment points at the proxy."""
    from s3server import EndpointProxy

    proxy = EndpointProxy(s3_server.endpoint)
    monkeypatch.setenv("AWS_ENDPOINT_URL", proxy.endpoint)
    yield proxy
    proxy.stop()


# --------------------------------------------------------------------------- the GCS and Azure emulators


@pytest.fixture(scope="session")
def gcs_server(tmp_path_factory):
    """fake-gcs-server on 127.0.0.1 (tests/emulators.py), started once per session (per xdist worker)."""
    from emulators import start_gcs

    server = start_gcs(tmp_path_factory.mktemp("fake-gcs-server"))
    yield server
    server.stop()


@pytest.fixture(scope="session")
def azurite_server(tmp_path_factory):
    """Azurite's Blob service on 127.0.0.1 (tests/emulators.py); skipped, and says so, without `npm ci`."""
    from emulators import AZURITE, start_azurite

    if not AZURITE.exists():
        pytest.skip(f"{AZURITE} is missing: run `npm ci` (make test does) to test az:// against Azurite")
    server = start_azurite(tmp_path_factory.mktemp("azurite"))
    yield server
    server.stop()


@pytest.fixture
def gcs_bucket(gcs_server, monkeypatch):
    """A fresh bucket on fake-gcs-server, the GCS client's environment pointing at it."""
    for key, value in gcs_server.env().items():
        monkeypatch.setenv(key, value)
    return gcs_server.new_bucket()


@pytest.fixture
def az_container(azurite_server, monkeypatch):
    """A fresh container on Azurite, the Azure client's environment pointing at it."""
    for key, value in azurite_server.env().items():
        monkeypatch.setenv(key, value)
    return azurite_server.new_bucket()
