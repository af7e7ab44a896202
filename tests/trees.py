"""Run trees that several CLI test files start from, built once per test session and copied where
a test writes.

`extracted_tree` (tests/conftest.py) is decode→extract of helpers.SMALL_RUN at TREE_TAPS: the
segments, the features of three taps and the hand model, what train_decoder, predict, export,
infer and a sweep need. A test that writes into a run tree takes `copy_tree(tree, tmp_path)`;
one that only reads may use the tree itself.

Under pytest-xdist the tree is built by the first worker that asks for it, in the folder every
worker of the session shares (the parent of each worker's base temp), under a file lock: a second
worker that needs it meanwhile waits for it rather than computing the same thing on the same two
cores. Each session builds its own (the folder is the session's), so a tree never outlives the
code that wrote it.
"""

from __future__ import annotations

import fcntl
import shutil
from pathlib import Path

from helpers import SMALL_RUN, ok, run_cli, with_overrides

# One sampling pass captures all three: block 8, 15 and 22 at step 2 of the 3-step schedule.
TREE_TAPS = ("L15_s2", "L8_s2", "L22_s2")

# The configuration of the tree and of every command run on a copy of it (a test adds what its
# own stage needs, e.g. decoder.train.steps, with helpers.with_overrides).
TREE = with_overrides(SMALL_RUN, f"extract.taps=[{','.join(TREE_TAPS)}]", "decoder.tap=L15_s2")


def session_folder(config, tmp_path_factory) -> Path:
    """The folder this session's workers share: under xdist the parent of each worker's base temp
    (pytest-N/, holding popen-gw0/, popen-gw1/...), in one process its own base temp."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if hasattr(config, "workerinput") else base


def shared_tree(folder: Path, name: str, build) -> Path:
    """`folder/name`, built by `build(path)` once per session: the first caller builds it under
    a lock, later callers (any worker) find it built."""
    folder.mkdir(parents=True, exist_ok=True)
    tree, built = folder / name, folder / f"{name}.built"  # `built` written last
    with open(folder / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not built.exists():
            shutil.rmtree(tree, ignore_errors=True)  # a build that died half-way
            build(tree)
            built.touch()
    return tree


def build_extracted(root: Path) -> None:
    """decode and extract in one driver (render, encode and finetune are skipped: fine-tuning is off)."""
    ok(run_cli("run", "stage=all", "stop_after=extract", f"paths.root={root}", *TREE, timeout=1800))


def copy_tree(tree: Path, tmp_path: Path, name: str = "run") -> Path:
    """A copy of `tree` at tmp_path/name, for a test that writes (times kept, as `cp -a` keeps them)."""
    target = tmp_path / name
    shutil.copytree(tree, target)
    return target
