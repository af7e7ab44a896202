"""The demo's stages at SMALL_RUN's size submitted as a Ray job (issue 34): `ray job submit
--working-dir <a clean copy>` to a Ray head with its job server, started by the test on
127.0.0.1. The job has its own runtime env (`env_vars` and the `working_dir`), its driver joins
the job's cluster (its items ran on that head, as its state API names it), the job succeeds, and
a resubmission skips everything."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
from helpers import REPO, SMALL_RUN, last_run_record, with_overrides

pytestmark = pytest.mark.e2e

RAY = str(Path(sys.executable).parent / "ray")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def clean_copy(target: Path) -> Path:
    """The checkout's files as a clone has them (tracked and not ignored): no venv, no runs."""
    names = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.split("\n")
    for name in filter(None, names):
        if (REPO / name).is_file():
            (target / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, target / name)
    return target


def ray_env() -> dict:
    """No PYTHONPATH: the job's code is its working_dir, which Ray puts first on the path."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "RAY_ADDRESS")}
    return env | {"RAY_DISABLE_DOCKER_CPU_WARNING": "1"}


def job_server(url: str, proc: subprocess.Popen, limit_s: float = 600):
    """A client of the head's job server, once it answers."""
    from ray.job_submission import JobSubmissionClient

    deadline = time.time() + limit_s  # a hang guard only
    while True:
        assert proc.poll() is None, f"ray start ended with {proc.returncode}"
        try:
            return JobSubmissionClient(url)
        except Exception:  # noqa: BLE001 — not up yet
            assert time.time() < deadline, "the job server never answered"
            time.sleep(2)


def stop(proc: subprocess.Popen) -> None:
    """End the head this test started: its `ray start --block`, then anything left in its session."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            continue
        time.sleep(2)  # its children end with it; a second signal reaches any that did not


def agent_log(temp: Path) -> str:
    """The tail of the head's dashboard agent log: why it has no HTTP server, when it has none."""
    logs = sorted(temp.glob("session_*/logs/dashboard_agent.log"))
    return "\n--- dashboard_agent.log ---\n" + logs[-1].read_text(errors="replace")[-3000:] if logs else ""


def wait_for_job(client, job_id: str, limit_s: float = 2400) -> str:
    from ray.job_submission import JobStatus

    deadline = time.time() + limit_s  # a hang guard only
    while time.time() < deadline:
        status = client.get_job_status(job_id)
        if status in (JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.STOPPED):
            return status
        time.sleep(2)
    raise AssertionError(f"job {job_id} did not end in {limit_s} s")


def test_the_small_run_runs_as_a_ray_job_on_the_jobs_cluster(tmp_path):
    from ray.job_submission import JobStatus
    from ray.util.state import list_nodes

    temp = Path(tempfile.mkdtemp(prefix="rj"))  # short: Ray's socket paths live under it
    port, dashboard = free_port(), free_port()
    head = [
        RAY, "start", "--head", "--block", f"--port={port}", "--node-ip-address=127.0.0.1",
        "--dashboard-host=127.0.0.1", f"--dashboard-port={dashboard}", "--include-dashboard=true", "--num-cpus=2",
        f"--temp-dir={temp}", "--dashboard-agent-listen-port=0",
    ]  # fmt: skip
    # The agent's HTTP port is fixed (52365) unless told: any other Ray on the machine (a test on the
    # other xdist worker) may hold it, and then this head's agent runs without its HTTP server (Ray
    # logs the bind failure and carries on) and every submission answers "No available agent" (CI,
    # 2026-12-25). 0: the agent binds a free port and reports it to the job server.
    # A session of its own: stopping it ends this head's processes only (never `ray stop`, which
    # ends every Ray on the machine).
    log = open(temp / "ray-start.log", "wb")
    proc = subprocess.Popen(head, env=ray_env(), stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        url = f"http://127.0.0.1:{dashboard}"
        client = job_server(url, proc)
        work = clean_copy(tmp_path / "clone")
        root = tmp_path / "run"  # absolute: a relative one would be under Ray's unpacked copy
        runtime_env = {"env_vars": {"VIDIHAND_JOB_MARK": "set-by-the-job"}}
        # SMALL_RUN: the demo's stages at 9 frames without fine-tuning. What this test is about (the
        # job's cluster, its runtime env, a resubmission) is the same for every stage, and
        # train_decoder's Ray Train fit inside the job is still one of them.
        # L15_s2: block 15 at step 2 of SMALL_RUN's 3-step schedule (the demo's tap, L15_s7, lies past its last step).
        size = with_overrides(SMALL_RUN, "extract.taps=[L15_s2]", "decoder.tap=L15_s2")
        demo = [sys.executable, "-m", "pipeline", "run", *size, f"paths.root={root}"]
        outcomes = []
        for attempt in ("first", "again"):
            submit = [
                RAY, "job", "submit", f"--address={url}", f"--submission-id=vidihand-{attempt}",
                f"--working-dir={work}", f"--runtime-env-json={json.dumps(runtime_env)}", "--no-wait", "--", *demo,
            ]  # fmt: skip
            for _ in range(24):  # the head's job agent takes a while to come up after the job server
                done = subprocess.run(submit, env=ray_env(), capture_output=True, text=True, timeout=600)
                if done.returncode == 0 or "try again later" not in done.stderr:
                    break
                time.sleep(5)
            assert done.returncode == 0, done.stderr[-3000:] + agent_log(temp)
            status = wait_for_job(client, f"vidihand-{attempt}")
            logs = client.get_job_logs(f"vidihand-{attempt}")
            assert status == JobStatus.SUCCEEDED, logs[-6000:]
            assert "RuntimeEnvSetupError" not in logs and "could not set up the runtime env" not in logs, logs[-6000:]
            outcomes.append(logs)
        # Its items ran on the job's cluster: the head the test started, not a private instance.
        nodes = {n.node_id for n in list_nodes(address=url)}
        record = last_run_record(root / "segments")
        assert {m["node_id"] for m in record["manifests"]} <= nodes and len(nodes) == 1
        assert (root / "decoders").is_dir() and list((root / "decoders").glob("*/result.json"))
        # The resubmission found every stage complete.
        ran = [line for line in outcomes[1].splitlines() if line.endswith("complete, skipped")]
        assert len(ran) >= 5, outcomes[1][-4000:]
    finally:
        stop(proc)
        log.close()
        shutil.rmtree(temp, ignore_errors=True)
