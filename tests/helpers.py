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
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

_SHARED_RAY: dict = {"cluster": None}


# The demo at a reduced size (4 sequences of 17 frames at 96x64, 10 decoder steps): the end-to-end
# replays of the documented commands and the demo on a bucket run it.
REDUCED_DEMO = [
    "dataset.kwargs.num_sequences=4",
    "dataset.kwargs.frames_per_sequence=17",
    "dataset.kwargs.width=96",
    "dataset.kwargs.height=64",
    "dataset.preprocess.height=64",
    "dataset.kwargs.test_fraction=0.25",
    "decoder.train.steps=10",
    "decoder.train.batch_size=2",
]


def reduced_demo(*changes: str) -> list[str]:
    """REDUCED_DEMO with `changes` (Hydra `key=value` overrides) applied: a key REDUCED_DEMO sets
    takes the new value in its place, a new key is appended. Every CLI test's data size is stated
    this way, as what differs from the reduced demo, so each key appears once on a command line."""
    return with_overrides(REDUCED_DEMO, *changes)


def with_overrides(base: list[str], *changes: str) -> list[str]:
    """`base` with `changes` applied, each key once (see reduced_demo)."""
    merged = {o.split("=", 1)[0]: o for o in base}
    merged.update({o.split("=", 1)[0]: o for o in changes})
    return list(merged.values())


# The CLI tests' usual size: the reduced demo at one 9-frame segment per sequence, 80x64 (a 3x4x5
# latent grid), 3 sampler steps, fine-tuning off. tests/trees.py builds its decode→extract tree
# once per session; the train_decoder, infer and sweep tests start from copies of it.
SMALL_RUN = reduced_demo(
    "dataset.kwargs.frames_per_sequence=9",
    "dataset.kwargs.width=80",
    "dataset.segment.num_frames=9",
    "extract.sampler.num_steps=3",
    "decoder.train.checkpoint_every=2",
    "decoder.train.log_every=1",
    "ray.num_cpus=2",
    "finetune.enabled=false",
)

# Three sequences of one 5-frame segment at 48x32 (a 2x2x3 latent grid), one of them test: the
# encode and finetune tests' size (render, encode and fine-tune steps cost per pixel).
TINY_CLIPS = reduced_demo(
    "dataset.kwargs.num_sequences=3",
    "dataset.kwargs.frames_per_sequence=5",
    "dataset.kwargs.width=48",
    "dataset.kwargs.height=32",
    "dataset.kwargs.test_fraction=0.34",
    "dataset.segment.num_frames=5",
    "dataset.preprocess.height=32",
    "ray.num_cpus=2",
)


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


_FORKSERVER: dict = {"proc": None, "socket": None, "dir": None}


def _forkserver_socket(env: dict) -> str:
    """The session's warm CLI (tests/cli_forkserver.py), started on first use."""
    proc = _FORKSERVER["proc"]
    if proc is not None and proc.poll() is None:
        return _FORKSERVER["socket"]
    import tempfile

    folder = tempfile.mkdtemp(prefix="vidihand-cli-")
    path = os.path.join(folder, "cli.sock")
    proc = subprocess.Popen(
        [sys.executable, str(REPO / "tests" / "cli_forkserver.py"), path],
        cwd=REPO,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        text=True,
    )
    ready = proc.stdout.readline()  # blocks until the imports are done (or the server died)
    if ready.strip() != "ready":
        proc.kill()
        raise RuntimeError(f"tests/cli_forkserver.py did not start (exit {proc.wait()}); run it by hand to see why")
    _FORKSERVER.update(proc=proc, socket=path, dir=folder)
    return path


def shutdown_forkserver() -> None:
    proc = _FORKSERVER["proc"]
    if proc is not None:
        proc.kill()
        proc.wait()
        import shutil

        shutil.rmtree(_FORKSERVER["dir"], ignore_errors=True)
    _FORKSERVER.update(proc=None, socket=None, dir=None)


def _cli_env(env: dict | None) -> dict:
    full_env = dict(os.environ, PYTHONPATH=str(REPO), RAY_DISABLE_DOCKER_CPU_WARNING="1")
    full_env.update(env or {})
    return full_env


def run_cli(
    *args: str, cwd: Path | None = None, env: dict | None = None, timeout: int = 1800, fresh: bool = False
) -> subprocess.CompletedProcess:
    """`python -m pipeline ARGS` in a process of its own, as a user would type it.

    The process is forked from the session's warm CLI (tests/cli_forkserver.py), which has
    imported torch, Ray, Hydra and diffusers once: the command runs the same `pipeline.cli.main`
    in its own process, cwd and environment, without paying the imports again. `fresh=True` (and
    any PYTHON* variable in `env`, which only a new interpreter reads) runs a new interpreter.
    Unless the test names its own `ray.address`, a `run` joins the session's shared Ray head.
    `timeout` is a hang guard only: a busy 2-core machine may make a run slow, never failed.
    """
    if args and args[0] == "run" and not any(a.startswith("ray.address=") for a in args):
        args = (args[0], f"ray.address={shared_ray_address()}", *args[1:])
    full_env = _cli_env(env)
    start = time.perf_counter()
    if fresh or any(k.startswith("PYTHON") and k != "PYTHONPATH" for k in env or {}):
        done = subprocess.run(
            [sys.executable, "-m", "pipeline", *args],
            cwd=cwd or REPO,
            env=full_env,
            capture_output=True,
            text=True,
            timeout=timeout,
        )
    else:
        done = _forked_cli(list(args), cwd or REPO, full_env, timeout)
    _log_cli_time(args, time.perf_counter() - start, done.returncode)
    return done


def _log_cli_time(args, seconds: float, code: int) -> None:
    """With VIDIHAND_CLI_TIMES=FILE, one JSON line per CLI run (the test, its arguments, seconds,
    exit code): where a slow test spends its time (`make test-durations` says which tests are slow)."""
    log = os.environ.get("VIDIHAND_CLI_TIMES")
    if not log:
        return
    test = os.environ.get("PYTEST_CURRENT_TEST", "").split(" ")[0]
    line = {"test": test, "args": [a for a in args if not a.startswith("ray.address=")], "seconds": round(seconds, 1)}
    with open(log, "a") as f:
        f.write(json.dumps({**line, "exit": code}) + "\n")


def _forked_cli(args: list[str], cwd: Path, env: dict, timeout: int) -> subprocess.CompletedProcess:
    import signal
    import socket
    import tempfile

    path = _forkserver_socket(_cli_env(None))
    with tempfile.TemporaryDirectory(prefix="vidihand-cli-out-") as out:
        request = {
            "argv": args,
            "cwd": str(Path(cwd).resolve()),
            "env": env,
            "stdout": os.path.join(out, "stdout"),
            "stderr": os.path.join(out, "stderr"),
        }
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as conn:
            conn.settimeout(timeout)
            conn.connect(path)
            stream = conn.makefile("rwb")
            stream.write((json.dumps(request) + "\n").encode())
            stream.flush()
            pid = int(stream.readline().split()[1])
            try:
                reply = stream.readline()
            except TimeoutError:
                os.kill(pid, signal.SIGKILL)
                raise subprocess.TimeoutExpired(["python", "-m", "pipeline", *args], timeout) from None
            if not reply.startswith(b"exit "):
                raise RuntimeError(f"tests/cli_forkserver.py died while running {args}")
            code = int(reply.split()[1])
        stdout = Path(request["stdout"]).read_text(errors="replace")
        stderr = Path(request["stderr"]).read_text(errors="replace")
    return subprocess.CompletedProcess(["python", "-m", "pipeline", *args], code, stdout, stderr)


def ok(result: subprocess.CompletedProcess) -> str:
    """The stdout of a CLI run that must have succeeded (else the ends of its output, to see why)."""
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result.stdout


def run_tree_files(root) -> dict[str, bytes]:
    """{key: bytes} of a run tree's data files on either storage (a folder or an `s3://` prefix),
    to compare a run on a disk with the same run on a bucket. Left out: what records when and where
    a run ran (run records, completion records with their time, the lock, the logs), local
    bookkeeping, TensorBoard's event file (its name holds the host and the time), and the result
    files that hold seconds and locations (compared field by field by the tests)."""
    from cache_schema.storage import storage_for

    store = storage_for(root)
    skip = ("/runs/", "/done/", "/.", "/tensorboard/", "/ray_train/", "logs/")
    return {
        k: store.read(k)
        for k in store.list()
        if not any(s in f"/{k}" for s in skip)
        and not k.endswith((".guard", "failures.json", "loop_result.json", "result.json", ".lock"))
    }


def assert_same_run_bytes(here: dict[str, bytes], there: dict[str, bytes]) -> None:
    """Two `run_tree_files` of the same run on two storages hold the same keys and bytes, except
    what records a place or a time: artifact.json's table stamps (mtimes on a disk, ETags on a
    store) and a checkpoint's state.json save time (compared without it)."""
    assert sorted(there) == sorted(here)
    differ = sorted(k for k in here if here[k] != there[k])
    assert [k for k in differ if not k.endswith(("artifact.json", "state.json"))] == []
    for key in (k for k in differ if k.endswith("state.json")):
        assert {**json.loads(here[key]), "saved_at": 0} == {**json.loads(there[key]), "saved_at": 0}, key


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


def write_tuned_vace(path: Path) -> Path:
    """A VACE-branch file that differs from the tiny backbone's own (its VACE weights nudged by
    0.01), as a fine-tuned phase would leave one: what a run that applies a checkpoint reads."""
    import torch

    from vidihand.backbone import TINY_BACKBONE, build_backbone, save_vace_checkpoint

    tuned = build_backbone(TINY_BACKBONE).transformer
    with torch.no_grad():
        for name, param in tuned.named_parameters():
            if name.startswith("vace_"):
                param.add_(0.01)
    save_vace_checkpoint(tuned, path)
    return path


def cameras(
    segment_ids,
    *,
    width: int = 64,
    height: int = 48,
    fx: float = 50.0,
    fy: float | None = None,
    num_frames: int = 5,
    fps: float = 30.0,
    split: str = "test",
    dataset: str | None = None,
    sequence: str | None = None,
    start_frame: int | None = None,
):
    """A cameras table (cache_schema.tables.cameras_table) of one pinhole camera per segment, its
    principal point at the image centre. Each `dataset/sequence/start` id gives its row's dataset,
    sequence and start frame unless `dataset`, `sequence` or `start_frame` names them."""
    from cache_schema.tables import cameras_table

    rows = []
    for sid in segment_ids:
        first, *middle, start = sid.split("/")
        rows.append(
            dict(
                segment_id=sid,
                dataset=dataset or first,
                sequence=sequence or "/".join(middle),
                start_frame=int(start) if start_frame is None else start_frame,
                num_frames=num_frames,
                fps=fps,
                width=width,
                height=height,
                fx=fx,
                fy=fx if fy is None else fy,
                cx=width / 2,
                cy=height / 2,
                split=split,
            )
        )
    return cameras_table(rows)
