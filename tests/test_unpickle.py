"""The one restricted unpickler (MANO files, datasets' annotation pickles) against crafted files.

Each crafted file is loaded in a fresh process: before the fix some of them crashed the
interpreter (a forged object array of chosen pointers) or hung it (a shared-reference bomb).
"""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vidihand.sources.files import load_npy, load_pickle

REPO = Path(__file__).resolve().parent.parent

try:  # numpy >= 2
    from numpy._core import multiarray, numeric
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core import multiarray, numeric


class _ObjectDtypeWithFlagsCleared:
    """`numpy.dtype('O8')` whose BUILD state clears its flags (NPY_ITEM_HASOBJECT among them)."""

    def __reduce__(self):
        return (np.dtype, ("O8", False, True), (3, "|", None, None, None, -1, -1, 0))


class _ForgedFromBuffer:
    """An 'object array' of pointers chosen by the file, through `_frombuffer`."""

    def __reduce__(self):
        return (numeric._frombuffer, (b"\x41" * 64, _ObjectDtypeWithFlagsCleared(), (8,), "C"))


class _ForgedReconstruct:
    """The same through `_reconstruct` and an array BUILD state with raw bytes."""

    def __reduce__(self):
        state = (1, (8,), _ObjectDtypeWithFlagsCleared(), False, b"\x41" * 64)
        return (multiarray._reconstruct, (np.ndarray, (0,), b"b"), state)


def _reference_bomb(levels: int = 60) -> list:
    value: list = []
    for _ in range(levels):
        value = [value, value]  # L_i = [L_{i-1}, L_{i-1}]: 2**60 values once expanded
    return value


def _deep_lists_in_a_dict(depth: int = 200_000) -> bytes:
    """{'k': [[[...]]]} 200,000 lists deep, written opcode by opcode (pickle.dumps would recurse)."""
    return b"\x80\x02}X\x01\x00\x00\x00k" + b"]" * depth + b"a" * (depth - 1) + b"s."


CRAFTED = {
    "forged_frombuffer": lambda: pickle.dumps({"v_template": _ForgedFromBuffer()}, protocol=2),
    "forged_frombuffer_p5": lambda: pickle.dumps({"v_template": _ForgedFromBuffer()}, protocol=5),
    "forged_reconstruct": lambda: pickle.dumps({"v_template": _ForgedReconstruct()}, protocol=2),
    "reference_bomb": lambda: pickle.dumps({"v_template": _reference_bomb()}, protocol=2),
    "deep_lists": _deep_lists_in_a_dict,
}
EXPECTED = {
    "forged_frombuffer": "object array made from raw bytes",
    "forged_frombuffer_p5": "object array made from raw bytes",
    "forged_reconstruct": "object array whose data is not a list",
    "reference_bomb": "reference bomb",
    "deep_lists": "nested more than",
}
LOADERS = {
    "mano": ("vidihand.hands.mano", "load_mano_pickle", "HandModelError"),
    "annotations": ("vidihand.sources.files", "load_pickle", "SourceError"),
}
_PROBE = """
import sys
from {module} import {function}
try:
    value = {function}(sys.argv[1])
except Exception as exc:
    print("REFUSED", type(exc).__name__, exc)
else:
    print("LOADED", repr(value)[:200])  # touching a forged object array is what crashes
"""


@pytest.mark.parametrize("loader", sorted(LOADERS))
@pytest.mark.parametrize("name", sorted(CRAFTED))
def test_crafted_pickle_is_refused_cleanly_naming_the_file(tmp_path, name, loader):
    path = tmp_path / f"{name}.pkl"
    path.write_bytes(CRAFTED[name]())
    module, function, error = LOADERS[loader]
    result = subprocess.run(
        [sys.executable, "-c", _PROBE.format(module=module, function=function), str(path)],
        capture_output=True,
        text=True,
        timeout=600,  # a hang guard only: a refusal takes well under a second
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )
    assert result.returncode == 0, f"the loader crashed (exit {result.returncode}): {result.stderr[-2000:]}"
    assert "Traceback" not in result.stderr, result.stderr[-2000:]
    assert result.stdout.startswith(f"REFUSED {error} {path}"), result.stdout[:500]
    assert EXPECTED[name] in result.stdout, result.stdout[:500]


def _legitimate() -> dict:
    holder = np.empty((), dtype=object)
    holder[()] = {"pose": np.arange(4.0)}
    return {
        "float": np.arange(6.0).reshape(2, 3),
        "fortran": np.asfortranarray(np.arange(6, dtype=np.float32).reshape(2, 3)),
        "big_endian": np.array([1, 2, 3], dtype=">i4"),
        "bool": np.array([True, False]),
        "text": np.array(["ab", "c"]),
        "bytes": np.array([b"xy"]),
        "complex": np.array([1 + 2j]),
        "scalar": np.float32(2.5),
        "int_scalar": np.int64(-7),
        "objects": holder,
        "shared": [np.ones(2)] * 3,
        "nested": {"a": (1, 2.0, "s", None, [np.zeros((0, 3))])},
    }


def _assert_same(a, b) -> None:
    assert type(a) is type(b), (type(a), type(b))
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            _assert_same(a[k], b[k])
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            _assert_same(x, y)
    elif isinstance(a, np.ndarray) and a.dtype == object:
        assert a.shape == b.shape
        for x, y in zip(a.ravel(), b.ravel(), strict=True):
            _assert_same(x, y)
    elif isinstance(a, (np.ndarray, np.generic)):
        assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
        if isinstance(a, np.ndarray):
            assert a.flags.f_contiguous == b.flags.f_contiguous and b.flags.writeable
    else:
        assert a == b


@pytest.mark.parametrize("protocol", [2, 4, 5])
def test_legitimate_arrays_round_trip(tmp_path, protocol):
    value = _legitimate()
    path = tmp_path / "ok.pkl"
    path.write_bytes(pickle.dumps(value, protocol=protocol))
    _assert_same(value, load_pickle(path))


def test_an_npy_dict_round_trips(tmp_path):
    np.save(tmp_path / "d.npy", {"pose": np.arange(3.0), "k": np.eye(3, dtype=np.float32)}, allow_pickle=True)
    loaded = load_npy(tmp_path / "d.npy")
    assert loaded.keys() == {"pose", "k"} and loaded["k"].dtype == np.float32 and loaded["pose"][2] == 2.0
