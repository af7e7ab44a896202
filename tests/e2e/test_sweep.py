"""Sweeps through the CLI on the session's decode→extract tree (tests/trees.py). Concurrent sweeps
(pipeline/sweep/) of two jobs on a local Ray of 2 CPUs, 1 CPU per job: overlapping training, the
same results as one job at a time, a failing job failing alone, and a kill -9 of the sweep's
driver resumed job by job from the checkpoints; and Hydra's own `-m` sweep of a single stage.

Two jobs, not the tree's three taps: every property here is one between two jobs (two trainings
overlap; the job after a failed one still runs; each job resumes from its own checkpoint), and
each job is a whole stage=all run (a Ray Train fit, predict, evaluate: about 50 s on this 2-core
machine), so a third job cost each sweep a third more for no case the second does not cover."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from helpers import REPO, _cli_env, run_cli, with_overrides
from safetensors.torch import load_file
from trees import TREE, TREE_TAPS, copy_tree

from vidihand.training.checkpoint import checkpoint_step, latest_checkpoint

pytestmark = pytest.mark.e2e

TAPS = TREE_TAPS[:2]
STEPS = 24
SMALL = with_overrides(TREE, f"decoder.train.steps={STEPS}")
# Each sweep starts its own local Ray of 2 CPUs; every job holds 1 (one Ray Train worker, one
# predict actor), so both fit at once.
SWEEP = [
    "-m",
    "sweep.poll_s=0.5",
    *with_overrides(SMALL, "ray.address=null", "ray.num_cpus=2", f"decoder.tap={','.join(TAPS)}"),
]


@pytest.fixture(scope="module")
def cache(extracted_tree):
    """Segments and the tree's taps' features (tests/trees.py: the sweeps below find them complete)."""
    return extracted_tree


@pytest.fixture(scope="module")
def concurrent(cache, tmp_path_factory):
    root = copy_tree(cache, tmp_path_factory.mktemp("sweep"), "concurrent")
    result = run_cli("run", *SWEEP, f"paths.root={root}", timeout=1800)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return root


def record(root):
    return json.loads((root / "sweep.json").read_text())


def weights(root, tap):
    return load_file(str(latest_checkpoint(root / "decoders" / tap) / "model.safetensors"))


def same_results(a, b):
    for tap in TAPS:
        wa, wb = weights(a, tap), weights(b, tap)
        assert wa.keys() == wb.keys()
        assert all((wa[k] == wb[k]).all() for k in wa), f"{tap}: the decoders differ"
        ma = json.loads((a / "evaluation" / tap / "metrics.json").read_text())
        mb = json.loads((b / "evaluation" / tap / "metrics.json").read_text())
        assert {k: ma[k] for k in ("facc", "mpjpe_p", "epe_p", "jitter")} == {
            k: mb[k] for k in ("facc", "mpjpe_p", "epe_p", "jitter")
        }


def test_jobs_train_at_once_and_match_one_at_a_time(cache, concurrent, tmp_path):
    body = record(concurrent)
    assert body["state"] == "finished" and body["cluster"]["cpus"] == 2
    assert [j["state"] for j in body["jobs"]] == ["done"] * len(TAPS)
    assert [j["tap"] for j in body["jobs"]] == list(TAPS)
    intervals = [(j["training"]["started"], j["training"]["ended"]) for j in body["jobs"]]
    # Every two training runs overlap: the latest start comes before the earliest end.
    assert max(s for s, _ in intervals) < min(e for _, e in intervals), intervals
    for tap in TAPS:
        assert json.loads((concurrent / "decoders" / tap / "result.json").read_text())["steps"] == STEPS
        assert (concurrent / "model" / tap / "bundle.json").exists()
    summary = (concurrent / "decoders" / "summary.md").read_text()
    assert all(f"| {tap} | {STEPS} |" in summary for tap in TAPS)  # rewritten once all jobs ended
    status = run_cli("status", f"paths.root={concurrent}", f"decoder.tap={TAPS[0]}", *SMALL).stdout
    assert "sweep (finished" in status and "2/2 done, 0 running, 0 queued, 0 failed" in status

    # One at a time, the same results: the failing-job test below runs its sweep with
    # sweep.max_concurrent=1 and compares its decoders with these (one sweep of two jobs fewer).

    rerun = run_cli("run", *SWEEP, f"paths.root={concurrent}", timeout=1200)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    assert "2 job(s) complete already, skipped" in rerun.stdout
    assert [j["state"] for j in record(concurrent)["jobs"]] == ["skipped"] * len(TAPS)


def test_a_failing_job_fails_alone_one_at_a_time_and_a_rerun_runs_only_it(cache, concurrent, tmp_path):
    root = copy_tree(cache, tmp_path, "faulty")
    # One job at a time; job #0's training process dies after its checkpoint of step 4, as a kill -9
    # would, and job #1 still runs after it.
    serial = [*SWEEP, "sweep.max_concurrent=1"]
    failed = run_cli(
        "run", *serial, f"paths.root={root}", "+faults.crash_at_step=4", "+faults.sweep_jobs=[0]", timeout=1800
    )
    assert failed.returncode == 1, failed.stdout[-2000:] + failed.stderr[-3000:]
    assert f"job #0 (decoder.tap={TAPS[0]}) failed" in failed.stderr
    states = {j["tap"]: j["state"] for j in record(root)["jobs"]}
    assert states == {TAPS[0]: "failed", TAPS[1]: "done"}
    assert checkpoint_step(root / "decoders" / TAPS[0]) == 4
    assert not (root / "decoders" / TAPS[0] / "result.json").exists()
    runs = sorted((j["started"], j["ended"]) for j in record(root)["jobs"])
    assert all(a[1] <= b[0] for a, b in zip(runs, runs[1:])), runs  # one at a time

    rerun = run_cli("run", *serial, f"paths.root={root}", timeout=1800)
    assert rerun.returncode == 0, rerun.stderr[-3000:]
    jobs = record(root)["jobs"]
    assert [j["state"] for j in jobs] == ["done", "skipped"]
    assert jobs[0]["start_step"] == 4  # resumed from its own checkpoint
    assert json.loads((root / "decoders" / TAPS[0] / "result.json").read_text())["steps"] == STEPS
    # Trained one at a time (and one of them resumed), every decoder is the concurrent sweep's.
    same_results(concurrent, root)


def step_now(decoder):
    """The decoder's checkpoint step while it trains (0 before the first, or while one is renamed in)."""
    try:
        return checkpoint_step(decoder)
    except (OSError, ValueError, KeyError):
        return 0


def test_killed_driver_resumes_every_job_from_its_checkpoint(cache, concurrent, tmp_path):
    root = copy_tree(cache, tmp_path, "killed")
    driver = subprocess.Popen(
        [sys.executable, "-m", "pipeline", "run", *SWEEP, f"paths.root={root}"],
        cwd=REPO,
        env=_cli_env(None),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    decoders = [root / "decoders" / tap for tap in TAPS]
    deadline = time.time() + 1500
    try:
        # Kill once every job has a checkpoint and none has finished training.
        while time.time() < deadline and driver.poll() is None:
            steps = [step_now(d) for d in decoders]
            if all(s >= 2 for s in steps):
                break
            time.sleep(0.2)
        assert driver.poll() is None, "the sweep ended before every job had a checkpoint"
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait()
    finally:
        if driver.poll() is None:
            driver.kill()
    at_kill = [checkpoint_step(d) for d in decoders]
    assert not all((d / "result.json").exists() for d in decoders), "every job had finished before the kill"
    time.sleep(5)  # the jobs die with the driver (PR_SET_PDEATHSIG); their last checkpoints stay
    after = [checkpoint_step(d) for d in decoders]
    time.sleep(3)
    assert [checkpoint_step(d) for d in decoders] == after, "a job kept training after its driver was killed"

    resumed = run_cli("run", *SWEEP, f"paths.root={root}", timeout=1800)
    assert resumed.returncode == 0, resumed.stdout[-2000:] + resumed.stderr[-3000:]
    jobs = record(root)["jobs"]
    for job, step in zip(jobs, after):
        assert job["state"] in ("done", "skipped")
        if job["state"] == "done":
            assert job["start_step"] == step and step >= at_kill[jobs.index(job)] >= 2
    same_results(concurrent, root)  # resumed, every decoder is the one an uninterrupted sweep trains


def test_multirun_sweep_over_taps_trains_one_decoder_each_and_tabulates(cache, tmp_path):
    """A `-m` sweep of stage=train_decoder alone (the sweeps above run stage=all per job)."""
    root = copy_tree(cache, tmp_path, "single_stage")
    swept = run_cli(
        "run",
        "-m",
        "stage=train_decoder",
        f"paths.root={root}",
        *with_overrides(TREE, "decoder.tap=L15_s2,L8_s2", "decoder.train.steps=2"),
        timeout=1200,
    )
    assert swept.returncode == 0, swept.stdout[-2000:] + swept.stderr[-3000:]
    for tap in ("L15_s2", "L8_s2"):
        assert json.loads((root / "decoders" / tap / "result.json").read_text())["steps"] == 2
    summary = (root / "decoders" / "summary.md").read_text()
    assert "| L15_s2 | 2 |" in summary and "| L8_s2 | 2 |" in summary
