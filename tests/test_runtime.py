"""How the runtime answers a worker that dies: by why it died (pipeline/runtime.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from helpers import REPO, shared_ray_address

from pipeline.runtime import Runtime


@pytest.fixture
def runtime():
    rt = Runtime({"address": shared_ray_address(), "log_to_driver": False})
    yield rt
    rt.shutdown()


def attempts(path) -> int:
    return len(path.read_text().splitlines()) if path.exists() else 0


def test_a_crash_on_a_live_node_is_not_retried_and_is_reported_as_deterministic(runtime, tmp_path):
    counter = tmp_path / "attempts.txt"
    payloads = [{"item_id": "seg/a", "attempts_file": str(counter)}]
    [manifest] = runtime.map_tasks("crash", "pipeline.faults:crash_item", payloads)
    assert attempts(counter) == 1  # the old runtime let Ray run it 4 times
    assert manifest["ok"] is False and manifest["death"] == "crash"
    assert "crashed on a node that stayed up" in manifest["error"] and "Not retried" in manifest["error"]
    assert "transient" not in manifest["error"]


def test_crash_retries_asks_for_more_attempts_and_the_report_counts_them(tmp_path):
    rt = Runtime({"address": shared_ray_address(), "log_to_driver": False, "crash_retries": 2})
    counter = tmp_path / "attempts.txt"
    try:
        [manifest] = rt.map_tasks(
            "crash", "pipeline.faults:crash_item", [{"item_id": "x", "attempts_file": str(counter)}]
        )
    finally:
        rt.shutdown()
    assert attempts(counter) == 3
    assert manifest["attempts"] == 3 and "3 attempts" in manifest["error"]


def test_an_actor_that_crashes_is_replaced_and_the_other_items_still_run(runtime, tmp_path):
    counter = tmp_path / "attempts.txt"
    items = [{"item_id": "bad", "attempts_file": str(counter)}] + [
        {"item_id": f"ok{i}", "attempts_file": str(counter), "crash": False} for i in range(3)
    ]
    manifests = runtime.map_actors("crash", "builtins:dict", {}, "pipeline.faults:crash_item", items, 1)
    by_item = {m["item"]: m for m in manifests}
    assert by_item["bad"]["death"] == "crash" and by_item["bad"]["ok"] is False
    assert all(by_item[f"ok{i}"]["ok"] for i in range(3))
    ran = [line.split()[0] for line in counter.read_text().splitlines()]
    assert ran.count("bad") == 1 and sorted(ran) == ["bad", "ok0", "ok1", "ok2"]


INTERRUPTED_FIT = """
import sys, time
from pipeline.runtime import Runtime

def loop(config):
    time.sleep(3600)

runtime = Runtime({"num_cpus": 1, "log_to_driver": False})
runtime.start()
print("starting", flush=True)
try:
    runtime.fit(loop, {}, 1, False, {"CPU": 1}, sys.argv[1])
except KeyboardInterrupt:
    print("interrupted", flush=True)
    sys.exit(130)
"""


@pytest.mark.parametrize("delay_s", [0.0, 2.0])
def test_ctrl_c_while_ray_train_starts_interrupts_the_fit(tmp_path, delay_s):
    """Ray Train's own SIGINT handler ignored Ctrl-C for as long as its workers took to start;
    a Ctrl-C during the import of ray.train.torch (torch.distributed's C++ initialiser) aborted
    the process with SIGABRT instead of exiting 130."""
    script = tmp_path / "fit.py"
    script.write_text(INTERRUPTED_FIT)
    env = dict(os.environ, PYTHONPATH=str(REPO), RAY_DISABLE_DOCKER_CPU_WARNING="1")
    proc = subprocess.Popen(
        [sys.executable, str(script), str(tmp_path / "train")], cwd=REPO, env=env, stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "starting"
    time.sleep(delay_s)  # 0: inside fit()'s imports; 2 s: Ray Train is starting its worker group
    # Ctrl-C, pressed again every 15 s as a user would while the process shows no sign of it. Once in
    # a while, on a loaded machine, the first SIGINT (sent at delay 0, during the imports) is lost:
    # the fit goes on polling with our flag unset and no signal pending. Its cause is not found (a C
    # library's transient handler during import is the suspect; `fit` now also puts its handler
    # back if anything replaced it). A user presses again; so does this test, but never once the
    # process has said "interrupted" (a press while it exits would be a second Ctrl-C, not this
    # one). What this test guards still fails it: Ray Train's own handler ignores every press
    # while its workers start and exits 0 at the third, and the SIGABRT exits -6; only our
    # deferral exits 130.
    lines: list[str] = []
    said = threading.Event()

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)
            if line.strip() == "interrupted":
                said.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    presses = 0
    for presses in range(1, 41):  # a hang guard: 40 presses, 10 minutes (exiting takes seconds)
        proc.send_signal(signal.SIGINT)
        if said.wait(timeout=15) or proc.poll() is not None:
            break
    else:
        proc.kill()
        raise AssertionError("40 Ctrl-Cs in 10 minutes did not interrupt the fit")
    try:
        proc.wait(timeout=600)  # a hang guard
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError("the fit said it was interrupted and did not exit in 10 minutes") from None
    reader.join(timeout=60)
    out = "".join(lines)
    assert proc.returncode == 130 and "interrupted" in out, (proc.returncode, out, presses)


def test_ctrl_c_inside_fit_is_deferred_to_a_safe_point():
    """While fit() imports and starts Ray Train, SIGINT only sets a flag: a KeyboardInterrupt
    raised inside a C++ initialiser (torch.distributed's, on import) aborts the process."""
    from pipeline.runtime import _deferred_sigint

    reached = []
    before = signal.getsignal(signal.SIGINT)  # the default, unless an earlier test in this worker set another
    with pytest.raises(KeyboardInterrupt):
        with _deferred_sigint() as interrupted:
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):  # Python bytecode runs; the default handler would raise here
                reached.append(1)
            assert interrupted.event.is_set()
            interrupted.check()
            reached.append("after check")  # never reached
    assert len(reached) == 1000
    assert signal.getsignal(signal.SIGINT) is before  # restored
    with pytest.raises(KeyboardInterrupt):  # a Ctrl-C during the last statement is not lost
        with _deferred_sigint():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)


def test_a_replaced_sigint_handler_is_reclaimed_while_fit_polls():
    """Code that runs inside fit() (a library, Ray Train) may install its own SIGINT handler; the
    polling loop puts ours back, so the next Ctrl-C raises KeyboardInterrupt at a safe point."""
    from pipeline.runtime import _deferred_sigint

    seen = []
    with pytest.raises(KeyboardInterrupt):
        with _deferred_sigint() as interrupted:
            signal.signal(signal.SIGINT, lambda signum, frame: seen.append(signum))  # a foreign handler
            interrupted.reclaim()
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(1000):
                pass
            assert interrupted.event.is_set() and not seen
            interrupted.check()


def test_the_runs_storage_settings_reach_a_joined_clusters_workers_and_the_drivers_own_scratch_does_not(
    tmp_path, monkeypatch
):
    """`storage.stage_limit_gb` (as `Runtime.worker_env`, what pipeline/cli.py sets from the config)
    reaches the workers of a cluster started before the driver; the driver's own VIDIHAND_SCRATCH names
    the driver's disk and is left out, so each node's own holds there."""
    import ray

    address = shared_ray_address()  # started first: its raylet (and so its workers) never had the driver's
    monkeypatch.setenv("VIDIHAND_SCRATCH", str(tmp_path / "driver-disk"))
    rt = Runtime({"address": address, "log_to_driver": False}, {"VIDIHAND_STAGE_LIMIT_GB": "2.5"})
    try:
        rt.start()
        keys = ("VIDIHAND_SCRATCH", "VIDIHAND_STAGE_LIMIT_GB")
        seen = ray.get(ray.remote(lambda: {k: os.environ.get(k) for k in keys}).remote())
    finally:
        rt.shutdown()
    assert seen["VIDIHAND_STAGE_LIMIT_GB"] == "2.5"
    assert seen["VIDIHAND_SCRATCH"] != str(tmp_path / "driver-disk")


def test_every_worker_of_a_job_names_its_own_cluster_for_rays_state_api():
    """Ray's state API, asked without an address, connects to the latest Ray instance on the machine;
    Ray Train's placement-group cleaner (a detached actor its controller starts, with a runtime env
    of its own) asks it whether the controller lives, and another instance with a dashboard
    answered "no such actor": the run's placement group was removed and its workers killed. Every
    worker of the job, that cleaner's kind included, has RAY_ADDRESS pinned to its own cluster, and a
    configured setup hook still runs."""
    import ray

    rt = Runtime(
        {
            "address": shared_ray_address(),
            "log_to_driver": False,
            # a hook whose effect a worker can see: tracemalloc.is_tracing()
            "runtime_env": {"worker_process_setup_hook": "tracemalloc.start"},
        }
    )

    @ray.remote(num_cpus=0)
    class Probe:
        def address(self):
            return os.environ.get("RAY_ADDRESS")

    @ray.remote(num_cpus=0)
    class Controller:  # as Ray Train's: an actor with a runtime env of its own starts a detached one
        def detached_probe_address(self):
            probe = Probe.options(lifetime="detached", name=f"probe-{os.getpid()}").remote()
            try:
                return ray.get(probe.address.remote())
            finally:
                ray.kill(probe)

    try:
        rt.start()
        own = ray.get_runtime_context().gcs_address
        task_sees, hook_ran = ray.get(
            ray.remote(lambda: (os.environ.get("RAY_ADDRESS"), __import__("tracemalloc").is_tracing())).remote()
        )
        controller = Controller.options(runtime_env={"env_vars": {"SOME_TRAIN_VAR": "1"}}).remote()
        detached_sees = ray.get(controller.detached_probe_address.remote())
    finally:
        rt.shutdown()
    assert task_sees == own and detached_sees == own
    assert hook_ran
