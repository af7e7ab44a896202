"""A run submitted as a Ray job (`ray job submit`, a KubeRay RayJob): join the job's cluster, and
add the pipeline's runtime env to the job's without a conflict.

How a driver knows it is a job's entrypoint: Ray's job supervisor starts the entrypoint with
`RAY_JOB_CONFIG_JSON_ENV_VAR` (the job's runtime env and metadata, `job_submission_id` among them)
and `RAY_ADDRESS` (the cluster's GCS address) in its environment
(ray/dashboard/modules/job/job_supervisor.py: `_get_driver_env_vars`). `RAY_JOB_ID` is not a sign:
the supervisor strips it from the entrypoint's environment (one of Ray's internal flags), and
`RAY_ADDRESS` alone is not one either: a shell that exports it, or a colleague's `ray start`, is
exactly the foreign Ray the default `ray=local` must never join. So only the job config counts.

Inside a job, `ray.init` merges the job's runtime env with the one the driver passes: per key,
and `env_vars` per variable; a key (or variable) both set is a conflict and `ray.init` raises
(ray/runtime_env/runtime_env.py: `_merge_runtime_env`, ray-project/ray#39208). The job's values
are the operator's, so they win: the driver passes only what the job does not set.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass, field

log = logging.getLogger(__name__)

JOB_CONFIG_ENV = "RAY_JOB_CONFIG_JSON_ENV_VAR"  # ray._private.runtime_env.constants
SETUP_HOOK = "worker_process_setup_hook"


@dataclass(frozen=True)
class RayJob:
    """The Ray job this driver is the entrypoint of."""

    submission_id: str | None
    address: str  # the cluster the job runs on (the supervisor's RAY_ADDRESS, else "auto")
    runtime_env: dict = field(default_factory=dict)  # the job-level runtime env


def current_job(environ: Mapping[str, str] = os.environ) -> RayJob | None:
    """The Ray job whose entrypoint this process is, or None (a terminal, a SLURM step, a test)."""
    text = environ.get(JOB_CONFIG_ENV)
    if not text:
        return None
    try:
        config = json.loads(text)
    except ValueError:
        log.warning("%s is set but is not JSON; not taken for a Ray job", JOB_CONFIG_ENV)
        return None
    metadata = config.get("metadata") or {}
    return RayJob(
        submission_id=metadata.get("job_submission_id"),
        address=environ.get("RAY_ADDRESS") or "auto",
        runtime_env=dict(config.get("runtime_env") or {}),
    )


def within_job(ours: dict, job_env: Mapping) -> tuple[dict, list[str]]:
    """The part of the pipeline's runtime env `ours` that the job's `job_env` does not set, and one
    note per setting of ours the job's replaced (empty when they agree).

    A key the job sets is left to the job (`working_dir`, `pip`, ...); `env_vars` are taken per
    variable. The job's own `worker_process_setup_hook` replaces the pipeline's `pin_ray_address`,
    which is then not run: the note says how to chain both.
    """
    job_vars = dict(job_env.get("env_vars") or {})
    kept: dict = {}
    notes: list[str] = []
    for key, value in ours.items():
        if key == "env_vars":
            continue
        if key not in job_env:
            kept[key] = value
        elif key == SETUP_HOOK:
            notes.append(
                f"the job's runtime env sets its own {SETUP_HOOK} ({job_env[key]!r}): the pipeline's "
                f"({value}) does not run, so workers keep the RAY_ADDRESS their node gives them. To run "
                f"both, give the job {SETUP_HOOK}={value} and env_vars VIDIHAND_RAY_SETUP_HOOK={job_env[key]}"
            )
        elif job_env[key] != value:
            notes.append(f"ray.runtime_env.{key}: the job's runtime env sets it ({job_env[key]!r}); that one holds")
    env_vars = {}
    for name, value in dict(ours.get("env_vars") or {}).items():
        if name not in job_vars:
            env_vars[name] = value
        elif str(job_vars[name]) != str(value):
            notes.append(f"env var {name}: the job's runtime env sets {job_vars[name]!r}, not the run's {value!r}")
    if env_vars:
        kept["env_vars"] = env_vars
    return kept, notes


def connection(
    address: str | None, runtime_env: dict, environ: Mapping[str, str] = os.environ
) -> tuple[str | None, dict]:
    """Where `Runtime.start` connects and the runtime env it passes to `ray.init`.

    Args:
        address: `ray.address`; None (the default `ray=local`) means a private local Ray, except
            inside a Ray job, where it means the job's cluster.
        runtime_env: The pipeline's runtime env (`runtime.job_runtime_env`).

    Returns:
        The address to join (None: start a private local instance), and the runtime env: inside a
        job, only what the job's runtime env does not set (see `within_job`), whatever the address.
    """
    job = current_job(environ)
    if job is None:
        return address, runtime_env
    kept, notes = within_job(runtime_env, job.runtime_env)
    for note in notes:
        log.warning("Ray job %s: %s", job.submission_id or "?", note)
    return address or job.address, kept
