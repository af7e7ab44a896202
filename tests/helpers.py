"""Helpers the tests import: run the real CLI as a user would, read run records.

CLI runs share one local Ray head per test session (started on the first CLI run, stopped at
the end of the session by conftest.py), which saves a Ray start per call; `ray=local` start-up
itself is exercised by tests/test_cluster.py and `make demo`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

_SHARED_RAY: dict = {"cluster": None}


def shared_ray_address() -> str:
    """The session's local Ray head (2 CPUs), started on first use."""
    if _SHARED_RAY["cluster"] is None:
        from ray.cluster_utils import Cluster

        _SHARED_RAY["cluster"] = Cluster(
            initialize_head=True, head_node_args={"num_cpus": 2, "include_dashboard": False}
        )
    return _SHARED_RAY["cluster"].address


def shared_ray_node_ids() -> set[str]:
    """The node ids of the session's shared Ray head (started on first use)."""
    shared_ray_address()
    return {n.node_id for n in _SHARED_RAY["cluster"].list_all_nodes()}


def shutdown_shared_ray() -> None:
    if _SHARED_RAY["cluster"] is not None:
        _SHARED_RAY["cluster"].shutdown()
        _SHARED_RAY["cluster"] = None


def run_cli(
    *args: str, cwd: Path | None = None, env: dict | None = None, timeout: int = 1800
) -> subprocess.CompletedProcess:
    """`python -m pipeline ARGS` in a fresh process, as a user would type it.

    Unless the test names its own `ray.address`, a `run` joins the session's shared Ray head.
    `timeout` is a hang guard only: a busy 2-core machine may make a run slow, never failed.
    """
    if args and args[0] == "run" and not any(a.startswith("ray.address=") for a in args):
        args = (args[0], f"ray.address={shared_ray_address()}", *args[1:])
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


def rot_bits(path: Path, flips: int, seed: int) -> None:
    """Bit rot: `flips` random bytes of `path` inverted, its size and mtime kept (what a cheap
    size/mtime check cannot see)."""
    import random

    st = path.stat()
    blob = bytearray(path.read_bytes())
    for i in random.Random(seed).sample(range(len(blob)), flips):
        blob[i] ^= 0xFF
    path.write_bytes(bytes(blob))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
