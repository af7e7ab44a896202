"""A run submitted as a Ray job joins the job's cluster and adds its runtime env to the job's
without a conflict (pipeline/ray_job.py); a runtime env Ray cannot set up is named as such."""

from __future__ import annotations

import json
import os

import pytest
from helpers import shared_ray_address

from pipeline import ray_job
from pipeline.manifests import death_message, failure_kind
from pipeline.runtime import Runtime, job_runtime_env

HOOK = "pipeline.runtime.pin_ray_address"


def job_environ(runtime_env: dict, address: str = "127.0.0.1:6379", **extra) -> dict:
    """The environment Ray's job supervisor gives an entrypoint (job_supervisor._get_driver_env_vars)."""
    config = {"runtime_env": runtime_env, "metadata": {"job_submission_id": "raysubmit_test"}}
    return {ray_job.JOB_CONFIG_ENV: json.dumps(config), "RAY_ADDRESS": address, **extra}


def test_outside_a_job_the_address_is_left_as_configured_even_with_ray_address_set():
    ours = job_runtime_env(None, {"VIDIHAND_X": "1"})
    # RAY_ADDRESS alone (a shell's export, a colleague's `ray start`) is not a job: ray=local stays private.
    assert ray_job.current_job({"RAY_ADDRESS": "10.0.0.1:6379"}) is None
    assert ray_job.connection(None, ours, {"RAY_ADDRESS": "10.0.0.1:6379"}) == (None, ours)
    assert ray_job.connection("ray://head:10001", ours, {}) == ("ray://head:10001", ours)


def test_inside_a_job_no_address_means_the_jobs_cluster():
    job = ray_job.current_job(job_environ({}, address="10.0.0.5:6379"))
    assert job == ray_job.RayJob("raysubmit_test", "10.0.0.5:6379", {})
    assert ray_job.connection(None, {}, job_environ({}, address="10.0.0.5:6379"))[0] == "10.0.0.5:6379"
    assert ray_job.connection(None, {}, {ray_job.JOB_CONFIG_ENV: "{}"})[0] == "auto"  # no RAY_ADDRESS
    assert ray_job.connection("local", {}, job_environ({}))[0] == "local"  # an explicit choice holds


def test_the_jobs_runtime_env_keys_and_variables_are_left_to_the_job():
    ours = job_runtime_env(
        {"working_dir": "/here", "py_modules": ["/m"]}, {"VIDIHAND_A": "1", "VIDIHAND_B": "ours", "AWS_REGION": "x"}
    )
    job_env = {"working_dir": "gcs://_ray_pkg_abc.zip", "env_vars": {"VIDIHAND_A": "1", "VIDIHAND_B": "job"}}
    kept, notes = ray_job.within_job(ours, job_env)
    assert kept == {"py_modules": ["/m"], "worker_process_setup_hook": HOOK, "env_vars": {"AWS_REGION": "x"}}
    assert len(notes) == 2  # the replaced working_dir and VIDIHAND_B; VIDIHAND_A agrees
    assert any("working_dir" in n for n in notes) and any("VIDIHAND_B" in n and "'job'" in n for n in notes)
    # What Ray's merge refuses: a top-level key or an env var both set (ray/runtime_env/runtime_env.py).
    from ray.runtime_env.runtime_env import _merge_runtime_env

    assert _merge_runtime_env(job_env, ours) is None
    merged = _merge_runtime_env(job_env, kept)
    assert merged["working_dir"] == job_env["working_dir"] and merged["worker_process_setup_hook"] == HOOK
    assert merged["env_vars"] == {"VIDIHAND_A": "1", "VIDIHAND_B": "job", "AWS_REGION": "x"}


def test_a_jobs_own_setup_hook_replaces_the_pipelines_and_the_note_says_how_to_chain_them():
    kept, notes = ray_job.within_job(job_runtime_env(None, {}), {"worker_process_setup_hook": "mypkg.setup"})
    assert "worker_process_setup_hook" not in kept
    [note] = notes
    assert "VIDIHAND_RAY_SETUP_HOOK=mypkg.setup" in note and HOOK in note


def test_a_runtime_env_setup_failure_is_named_with_rays_reason_not_as_a_native_crash():
    from ray.exceptions import RuntimeEnvSetupError

    exc = RuntimeEnvSetupError("Failed to download working_dir package gcs://_ray_pkg_x.zip: not found")
    assert failure_kind(exc) == "runtime_env"
    text = death_message("runtime_env", exc, 1)
    assert "runtime env" in text and "gcs://_ray_pkg_x.zip: not found" in text and "not retried" in text
    assert "native" not in text and "crash" not in text


def test_an_item_whose_runtime_env_fails_is_not_resubmitted():
    from ray.exceptions import RuntimeEnvSetupError

    from pipeline.manifests import Retries

    exc = RuntimeEnvSetupError("pip install failed")
    assert Retries({}).allow("x", failure_kind(exc), exc) is False


@pytest.fixture
def in_a_job(monkeypatch, tmp_path):
    """This process as a job's entrypoint on the shared test head: the job's runtime env sets an
    env var the driver has too (as the supervisor gives it) and a working_dir."""
    import ray

    if ray.is_initialized():
        ray.shutdown()
    package = tmp_path / "job_dir"
    package.mkdir()
    (package / "marker.txt").write_text("the job's working dir")
    job_env = {"env_vars": {"VIDIHAND_JOB_VAR": "from-job"}, "working_dir": str(package)}
    for key, value in job_environ(job_env, address=shared_ray_address()).items():
        monkeypatch.setenv(key, value)
    monkeypatch.setenv("VIDIHAND_JOB_VAR", "from-job")  # the supervisor's actor runs with the job's env_vars
    yield package
    if ray.is_initialized():
        ray.shutdown()


def test_a_job_driver_joins_the_jobs_cluster_and_its_workers_get_both_runtime_envs(in_a_job, tmp_path):
    import ray

    # ray=local's settings (no address), with a configured working_dir and env var of the run's own.
    configured = {"working_dir": str(tmp_path), "env_vars": {"A": "b"}}
    rt = Runtime({"address": None, "log_to_driver": False, "runtime_env": configured}, {"VIDIHAND_STAGE_LIMIT_GB": "1"})
    rt.start()  # before the merge, ray.init raised: VIDIHAND_JOB_VAR and working_dir were set twice
    try:
        own = ray.get_runtime_context().gcs_address
        assert own == shared_ray_address()  # the job's cluster, not a private instance

        @ray.remote(num_cpus=0)
        def seen():
            return {
                k: os.environ.get(k) for k in ("VIDIHAND_JOB_VAR", "A", "VIDIHAND_STAGE_LIMIT_GB", "RAY_ADDRESS")
            } | {"marker": os.path.exists("marker.txt")}

        assert ray.get(seen.remote()) == {
            "VIDIHAND_JOB_VAR": "from-job",
            "A": "b",
            "VIDIHAND_STAGE_LIMIT_GB": "1",
            "RAY_ADDRESS": own,  # pin_ray_address ran: the pipeline's setup hook is in
            "marker": True,  # the job's working_dir, not the configured one
        }
    finally:
        rt.shutdown()


def test_a_private_instance_prestarts_no_workers_and_a_joined_cluster_keeps_its_own_settings(monkeypatch):
    """`ray=local` starts Ray with PRIVATE_RAY_SYSTEM_CONFIG; joining a cluster passes none (a
    running cluster's system config is its operator's, and Ray refuses one from a joining driver)."""
    import ray

    from pipeline.runtime import PRIVATE_RAY_SYSTEM_CONFIG

    calls = []
    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    monkeypatch.setattr(ray, "init", lambda **kwargs: calls.append(kwargs))
    Runtime({"num_cpus": 2}).start()
    Runtime({"address": "10.0.0.1:6379"}).start()
    private, joined = calls
    assert private["address"] == "local" and private["num_cpus"] == 2
    assert private["_system_config"] == PRIVATE_RAY_SYSTEM_CONFIG == {"prestart_worker_first_driver": False}
    assert joined["address"] == "10.0.0.1:6379" and "_system_config" not in joined
