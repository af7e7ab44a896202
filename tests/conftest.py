"""Shared fixtures: run the real CLI as a subprocess, write small videos with OpenCV."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


SHARED_RAY = {"address": None}  # set by the session fixture below


def run_cli(
    *args: str, cwd: Path | None = None, env: dict | None = None, timeout: int = 300
) -> subprocess.CompletedProcess:
    """`python -m pipeline ARGS` in a fresh process, as a user would type it.

    Unless the test names its own `ray.address`, the run joins the session's shared local Ray
    instance instead of starting one (saves seconds per call; `ray=local` startup itself is
    exercised by tests/test_cluster.py's local runs and by `make demo`).
    """
    if SHARED_RAY["address"] and not any(a.startswith("ray.address=") for a in args) and args and args[0] == "run":
        args = (args[0], f"ray.address={SHARED_RAY['address']}", *args[1:])
    full_env = dict(os.environ, PYTHONPATH=str(REPO), RAY_DISABLE_DOCKER_CPU_WARNING="1")
    full_env.update(env or {})
    return subprocess.run(
        [sys.executable, "-m", "pipeline", *args],
        cwd=cwd or REPO,
        env=full_env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def last_run_record(artifact_root: Path) -> dict:
    records = sorted((Path(artifact_root) / "runs").glob("*.json"))
    assert records, f"no run record under {artifact_root}"
    return json.loads(records[-1].read_text())


@pytest.fixture(scope="session", autouse=True)
def shared_ray():
    """One local Ray head (2 CPUs) for every CLI run of the session."""
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 2, "include_dashboard": False})
    SHARED_RAY["address"] = cluster.address
    yield cluster.address
    SHARED_RAY["address"] = None
    cluster.shutdown()


@pytest.fixture
def cli():
    return run_cli
