"""Session setup: the shared Ray head of CLI runs (tests/helpers.py), and the `slow` marker.

`make test-fast` runs `-m "not slow"`. A test is slow when it, or a fixture it uses, runs the
CLI in a subprocess or starts Ray (it calls one of SLOW_CALLS): found from the code itself, so a
new CLI test is never mistaken for a unit test. A unit test that is slow for another reason
carries `@pytest.mark.slow` itself.
"""

from __future__ import annotations

import pytest
from helpers import shutdown_forkserver, shutdown_shared_ray

SLOW_CALLS = {"run_cli", "Cluster"}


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
# take whole files in collection order, so starting with the long ones leaves short files to
# even out the end instead of one worker finishing a long file alone. Order only, never selection.
LONGEST_FIRST = [
    "test_end_to_end.py",
    "test_finetune.py",
    "test_train_decoder_stage.py",
    "test_infer.py",
    "test_cluster.py",
    "test_extract_stage.py",
    "test_decode_stage.py",
    "test_encode_stage.py",
    "test_render_stage.py",
    "test_runtime.py",
    "test_evaluate_stage.py",
    "test_global_batch.py",
]


def _file_rank(item) -> int:
    name = item.path.name
    return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)


def pytest_collection_modifyitems(config, items):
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
