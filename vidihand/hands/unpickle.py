"""One restricted unpickler for the pickles we read but did not write: the MANO files and the
datasets' annotation files.

A pickle can call any importable callable, so `pickle.load` on a tampered file runs its code.
`RestrictedUnpickler` resolves a global only through an allow-list and refuses everything else
at `find_class`, naming what the file asked for. Each kind of file has its own list:

- `MANO_PICKLES`: numpy arrays, scipy.sparse CSC/CSR matrices and chumpy objects, the latter two
  received by stand-ins (no scipy or chumpy import) that `plain_arrays` turns into numpy arrays;
- `NUMPY_PICKLES`: numpy arrays in plain containers (ARCTIC's object .npy files, HOI4D's pickles).
"""

from __future__ import annotations

import codecs
import copyreg
import io
import pickle
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np


class RefusedGlobalError(pickle.UnpicklingError):
    """The pickle asked for a class or function outside the MANO allow-list."""


@dataclass(frozen=True)
class AllowList:
    """What one kind of file may contain, and how a refusal reads.

    Attributes:
        globals: {(module, name): object} the unpickler may hand out.
        refusal: message of a refused global, formatted with `module` and `name`.
        error: exception class raised on a refusal.
        chumpy: whether any `chumpy.*` class is received by a `ChumpyStandIn`.
    """

    globals: Mapping[tuple[str, str], object]
    refusal: str
    error: type[Exception] = pickle.UnpicklingError
    chumpy: bool = False


# =========================================================================== stand-ins


class ChumpyStandIn:
    """Receives the pickled state of a chumpy object (`Ch`, `Select`, …) without importing chumpy.

    MANO's official pickles store some arrays as chumpy objects; their state holds the numbers
    (`x` for `Ch`; `a`, `idxs`, `preferred_shape` for `reordering.Select`), which is all we need.
    """

    chumpy_class = "chumpy.?"

    def __setstate__(self, state):
        if isinstance(state, tuple):  # (dict, slots) form
            merged = {}
            for part in state:
                merged.update(part or {})
            state = merged
        self.state = state

    def to_array(self) -> np.ndarray:
        st = getattr(self, "state", {})
        if "x" in st:
            return np.asarray(plain_arrays(st["x"]), dtype=np.float64)
        if "a" in st and "idxs" in st:  # chumpy.reordering.Select: a.ravel()[idxs]
            values = np.asarray(plain_arrays(st["a"])).ravel()[np.asarray(plain_arrays(st["idxs"])).ravel()]
            shape = st.get("preferred_shape")
            return values.reshape(tuple(shape)) if shape is not None else values
        if "a" in st and "newshape" in st:  # chumpy.reordering.Reshape
            return np.asarray(plain_arrays(st["a"])).reshape(tuple(st["newshape"]))
        raise pickle.UnpicklingError(
            f"chumpy object {self.chumpy_class} holds no array this reader understands "
            f"(state keys {sorted(st)}); re-save the file with plain numpy arrays (smplx tools/clean_ch.py)"
        )


class SparseStandIn:
    """Receives a pickled scipy.sparse CSC/CSR matrix (data, indices, indptr, shape) without scipy."""

    sparse_format = "csc"

    def __setstate__(self, state):
        self.state = state

    def to_array(self) -> np.ndarray:
        st = self.state
        shape = tuple(int(n) for n in st.get("_shape", st.get("shape")))
        data = np.asarray(st["data"], dtype=np.float64)
        indices = np.asarray(st["indices"], dtype=np.int64)
        counts = np.diff(np.asarray(st["indptr"], dtype=np.int64))
        # CSC: indptr runs over columns and indices are rows; CSR the other way round.
        outer = np.repeat(np.arange(len(counts)), counts)
        dense = np.zeros(shape, dtype=np.float64)
        if self.sparse_format == "csc":
            np.add.at(dense, (indices, outer), data)
        else:
            np.add.at(dense, (outer, indices), data)
        return dense


def plain_arrays(value):
    """Replace stand-ins by numpy arrays, recursively through dicts, lists and tuples."""
    if isinstance(value, (ChumpyStandIn, SparseStandIn)):
        return value.to_array()
    if isinstance(value, dict):
        return {k: plain_arrays(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(plain_arrays(v) for v in value)
    return value


# =========================================================================== allow-lists


def _numpy_globals() -> dict:
    try:  # numpy >= 2
        from numpy._core import multiarray, numeric
    except ImportError:  # pragma: no cover - numpy 1.x
        from numpy.core import multiarray, numeric
    table = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    for prefix in ("numpy.core", "numpy._core"):  # files written by Python 2 or numpy 1.x say numpy.core
        table[(f"{prefix}.multiarray", "_reconstruct")] = multiarray._reconstruct
        table[(f"{prefix}.multiarray", "scalar")] = multiarray.scalar
        table[(f"{prefix}.numeric", "_frombuffer")] = numeric._frombuffer  # protocol-5 re-saves
    return table


_CONTAINERS = {
    # Python-3-written protocol-2 pickles spell bytes as _codecs.encode(str, 'latin1').
    ("_codecs", "encode"): codecs.encode,
    ("copy_reg", "_reconstructor"): copyreg._reconstructor,
    ("copyreg", "_reconstructor"): copyreg._reconstructor,
    ("__builtin__", "object"): object,
    ("builtins", "object"): object,
}


def _sparse_globals() -> dict:
    table = {}
    for fmt in ("csc", "csr"):
        cls = type(f"{fmt}_matrix", (SparseStandIn,), {"sparse_format": fmt})
        for module in (f"scipy.sparse.{fmt}", f"scipy.sparse._{fmt}", "scipy.sparse"):
            table[(module, f"{fmt}_matrix")] = cls
    return table


MANO_PICKLES = AllowList(
    globals={
        **_numpy_globals(),
        **_CONTAINERS,
        ("__builtin__", "set"): set,
        ("builtins", "set"): set,
        ("__builtin__", "frozenset"): frozenset,
        ("builtins", "frozenset"): frozenset,
        **_sparse_globals(),
    },
    refusal="refusing to load global {module}.{name}: a MANO file only contains numpy, scipy.sparse "
    "and chumpy objects, so this file is not one (or has been tampered with)",
    error=RefusedGlobalError,
    chumpy=True,
)
NUMPY_PICKLES = AllowList(
    globals={**_numpy_globals(), **_CONTAINERS, ("collections", "OrderedDict"): dict},
    refusal="refusing to load {module}.{name}: these annotation files hold only numpy arrays, so this "
    "one is not such a file (or has been tampered with)",
)

_CHUMPY_CLASSES: dict[str, type] = {}  # one stand-in class per chumpy class name, made on first sight


# =========================================================================== the unpickler


class RestrictedUnpickler(pickle.Unpickler):
    """Admits only the globals of `allow`; refuses the rest with `allow.error(allow.refusal)`."""

    def __init__(self, file, allow: AllowList, **kwargs):
        super().__init__(file, **kwargs)
        self.allow = allow

    def find_class(self, module: str, name: str):
        if (module, name) in self.allow.globals:
            return self.allow.globals[(module, name)]
        if self.allow.chumpy and (module == "chumpy" or module.startswith("chumpy.")):
            key = f"{module}.{name}"
            if key not in _CHUMPY_CLASSES:
                _CHUMPY_CLASSES[key] = type(name, (ChumpyStandIn,), {"chumpy_class": key})
            return _CHUMPY_CLASSES[key]
        raise self.allow.error(self.allow.refusal.format(module=module, name=name))


def restricted_loads(raw: bytes, allow: AllowList):
    """Unpickle `raw` (Python 2 or 3; Python 2 strings read as latin-1) admitting only `allow`."""
    return RestrictedUnpickler(io.BytesIO(raw), allow, encoding="latin1").load()
