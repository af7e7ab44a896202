"""tests/trees.py's shared trees: built once however many processes of a session ask at once, and
built again when a build died half-way."""

from __future__ import annotations

import multiprocessing
import time

import pytest
from trees import shared_tree


def slow_build(tree):
    """A build that takes long enough for a second process to ask meanwhile; counts its runs."""
    tree.mkdir()
    time.sleep(0.5)
    (tree / "data").write_text("built")
    with open(tree.parent / "builds", "a") as f:
        f.write("x")


def ask(folder, queue):
    queue.put(str(shared_tree(folder, "t", slow_build)))


def test_two_processes_asking_at_once_get_one_build(tmp_path):
    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    workers = [context.Process(target=ask, args=(tmp_path, queue)) for _ in range(2)]
    for w in workers:
        w.start()
    for w in workers:
        w.join(timeout=60)
    assert [w.exitcode for w in workers] == [0, 0]
    assert {queue.get(timeout=5), queue.get(timeout=5)} == {str(tmp_path / "t")}
    assert (tmp_path / "builds").read_text() == "x"  # the second one waited and found it built
    assert (tmp_path / "t" / "data").read_text() == "built"


def test_a_build_that_died_is_started_again_from_nothing(tmp_path):
    def dies(tree):
        tree.mkdir()
        (tree / "half").write_text("")
        raise RuntimeError("the build died")

    with pytest.raises(RuntimeError, match="the build died"):
        shared_tree(tmp_path, "t", dies)
    assert shared_tree(tmp_path, "t", slow_build) == tmp_path / "t"
    assert sorted(p.name for p in (tmp_path / "t").iterdir()) == ["data"]  # nothing of the dead build
    assert shared_tree(tmp_path, "t", dies) == tmp_path / "t"  # built: not built again
