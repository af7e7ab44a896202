"""A warm `python -m pipeline`: imports the CLI's heavy modules once, then forks one child per call.

Every CLI test used to pay a fresh interpreter's imports (torch, Ray, Hydra, and diffusers' model
files, which alone take seconds) before its command did anything; the suite makes ~150 such calls.
This server, started once per test session by tests/helpers.py, imports them once and serves each
`run_cli` by forking: the child takes the caller's working directory, environment and argv, sends
its stdout/stderr to the caller's files and runs `pipeline.cli.main` exactly as `python -m pipeline`
does (an uncaught exception prints its traceback and exits 1). What differs from a fresh process is
only what was imported before the fork, so a test that depends on interpreter start-up (PYTHON*
variables, import-time environment) asks for a real subprocess (`run_cli(..., fresh=True)`).

Fork safety: the server never starts a thread, touches a torch tensor, opens a Ray connection or
configures logging before forking, so a child inherits no lock held by another thread.

Protocol (one request per connection, over a Unix socket only this user can reach): the client
sends one JSON line {argv, cwd, env, stdout, stderr}; the server answers `pid N`, then `exit CODE`
when the child ends (CODE < 0: killed by signal -CODE, as subprocess reports it).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import sys
import traceback

# What `python -m pipeline run` imports on its way to any stage, and what the stages import inside
# their functions; importing here is what each child no longer pays for.
WARM_MODULES = (
    "numpy",
    "torch",
    "pyarrow.parquet",
    "zarr",
    "hydra",
    "omegaconf",
    "ray",
    "ray.train",
    "ray.train.torch",
    "diffusers",
    "cv2",
    "av",
    "matplotlib",
    "pipeline.cli",
    "pipeline.runtime",
    "stages",
    "vidihand.backbone",
    "vidihand.decoder",
    "vidihand.evaluation",
    "vidihand.finetune.loop",
)


def _warm() -> None:
    import importlib

    import matplotlib

    matplotlib.use("Agg")  # what evaluate selects; a child that needs another backend sets its own
    for name in WARM_MODULES:
        try:
            importlib.import_module(name)
        except Exception as exc:  # a module missing here is imported by the child itself
            print(f"cli_forkserver: could not pre-import {name}: {exc!r}", file=sys.stderr)


def _child(request: dict) -> None:
    """Become `python -m pipeline ARGV` in the caller's cwd and environment; never returns."""
    code = 1
    try:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        devnull = os.open(os.devnull, os.O_RDONLY)
        os.dup2(devnull, 0)
        for fd, path in ((1, request["stdout"]), (2, request["stderr"])):
            out = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            os.dup2(out, fd)
            os.close(out)
        os.chdir(request["cwd"])
        os.environ.clear()
        os.environ.update(request["env"])
        sys.path[0] = os.getcwd()  # as `python -m` puts the working directory first
        sys.argv = ["-m", *request["argv"]]
        from pipeline.cli import main

        try:
            code = main(list(request["argv"]))
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        except BaseException:
            traceback.print_exc()
            code = 1
        import atexit

        atexit._run_exitfuncs()  # what interpreter exit would run (Ray's driver disconnect among them)
    except BaseException:
        traceback.print_exc()
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except Exception:
                pass
        os._exit(code if isinstance(code, int) else 1)


def _exit_code(status: int) -> int:
    if os.WIFSIGNALED(status):
        return -os.WTERMSIG(status)
    return os.WEXITSTATUS(status)


def serve(path: str) -> None:
    _warm()
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    old_umask = os.umask(0o077)
    try:
        server.bind(path)
    finally:
        os.umask(old_umask)
    server.listen(4)
    print("ready", flush=True)  # the client waits for this line before its first request
    while True:
        conn, _ = server.accept()
        with conn:
            stream = conn.makefile("rwb")
            line = stream.readline()
            if not line:
                continue
            request = json.loads(line)
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                server.close()
                conn.close()
                _child(request)
            stream.write(f"pid {pid}\n".encode())
            stream.flush()
            _, status = os.waitpid(pid, 0)
            try:
                stream.write(f"exit {_exit_code(status)}\n".encode())
                stream.flush()
            except OSError:  # the client gave up (its hang guard fired and it killed the child)
                pass


if __name__ == "__main__":
    serve(sys.argv[1])
