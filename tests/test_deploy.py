"""The launch files of deploy/ (issue 34): the image installs exactly the lock, and every pipeline
command they run composes against the config and is accepted, as the documented commands are
(tests/test_docs_commands.py). The image itself cannot be built here (no registry access)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import yaml
from test_docs_commands import PREFIX, Command, compose
from test_docs_commands import test_documented_command_composes_and_is_accepted as check_command

REPO = Path(__file__).resolve().parent.parent
DEPLOY = REPO / "deploy"
RAYJOB = DEPLOY / "kuberay" / "rayjob-vidihand-paper.yaml"
SBATCH = DEPLOY / "slurm" / "vidihand.sbatch"

__all__ = ["compose"]  # the documented-commands test's fixture, used here as is


def _run_lines(dockerfile: Path) -> list[str]:
    """The Dockerfile's RUN instructions, continuation lines joined."""
    text = re.sub(r"\\\n", " ", dockerfile.read_text())
    return [line.strip()[4:] for line in text.splitlines() if line.strip().startswith("RUN ")]


def _lock_pin(name: str) -> str:
    match = re.search(rf"^{name}==(\S+)", (REPO / "requirements" / "lock.txt").read_text(), re.M)
    return match.group(1)


def test_the_image_installs_exactly_the_lock_then_torch_then_the_project():
    installs = [line for line in _run_lines(DEPLOY / "Dockerfile") if "pip install" in line]
    lock = [i for i, line in enumerate(installs) if "-r requirements/lock.txt" in line]
    torch = [i for i, line in enumerate(installs) if "-r requirements/torch.txt" in line]
    project = [i for i, line in enumerate(installs) if re.search(r"--no-deps .*-e \.(\s|$)", line)]
    assert len(lock) == 1 and len(project) == 1 and torch, installs
    assert "--require-hashes" in installs[lock[0]] and "--no-deps" in installs[lock[0]]
    assert lock[0] < min(torch) and max(torch) < project[0]  # make setup's order (Makefile: why)
    assert "pip check" in installs[project[0]]
    # Python and Ray of the image are the lock's: its header's Python, its ray pin in the RayJob.
    header = (REPO / "requirements" / "lock.txt").read_text().splitlines()[1]
    python = re.search(r"Python (\d+\.\d+)", header).group(1)
    base = re.search(r"^ARG BASE_IMAGE=(\S+)", (DEPLOY / "Dockerfile").read_text(), re.M).group(1)
    assert base.startswith(f"python:{python}-"), (base, header)
    assert yaml.safe_load(RAYJOB.read_text())["spec"]["rayClusterSpec"]["rayVersion"] == _lock_pin("ray")


def _sbatch_command() -> Command:
    """The sbatch's pipeline command, its `VAR=${VAR:-default}` defaults filled in."""
    text = SBATCH.read_text()
    defaults = dict(re.findall(r"^(\w+)=\$\{\1:-([^}]*)\}", text, re.M))
    joined = re.sub(r"\\\n", " ", text)
    [line] = [ln for ln in joined.splitlines() if PREFIX in ln and not ln.lstrip().startswith("#")]
    command = line[line.index(PREFIX) :]
    for name, value in defaults.items():
        command = command.replace(f'"${name}', value).replace(f"${name}", value)
    command = command.replace('"', "")
    number = text[: text.index(PREFIX)].count("\n") + 1
    return Command(str(SBATCH.relative_to(REPO)), number, command)


def entrypoints() -> list[Command]:
    job = yaml.safe_load(RAYJOB.read_text())["spec"]
    return [Command(str(RAYJOB.relative_to(REPO)), 1, job["entrypoint"]), _sbatch_command()]


def test_every_entrypoint_in_deploy_composes_and_is_accepted(compose, tmp_path):
    found = entrypoints()
    assert [c.text.split()[4] for c in found] == ["experiment=vidihand_paper"] * 2
    assert "paths.root=s3://vidihand-runs/vidihand_paper" in shlex.split(found[1].text)
    for command in found:
        assert "$" not in command.text, command
        check_command(command, compose, tmp_path)


def test_the_rayjobs_runtime_env_takes_the_pipelines_additions_without_a_conflict():
    from ray.runtime_env.runtime_env import _merge_runtime_env

    from pipeline import ray_job
    from pipeline.runtime import job_runtime_env

    job = yaml.safe_load(RAYJOB.read_text())["spec"]
    assert job["shutdownAfterJobFinishes"] is True
    job_env = yaml.safe_load(job["runtimeEnvYAML"])
    # The driver inherits the job's env_vars (the supervisor runs with them) and forwards its own.
    ours = job_runtime_env(None, {**job_env["env_vars"], "VIDIHAND_STAGE_LIMIT_GB": "50.0"})
    assert _merge_runtime_env(job_env, ours) is None  # passed whole, Ray's merge would refuse it
    kept, notes = ray_job.within_job(ours, job_env)
    merged = _merge_runtime_env(job_env, kept)
    assert merged["env_vars"]["VIDIHAND_STAGE_LIMIT_GB"] == "50.0" and not notes
    assert merged["worker_process_setup_hook"] == "pipeline.runtime.pin_ray_address"
