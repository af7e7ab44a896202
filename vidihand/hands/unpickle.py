"""One restricted unpickler for the pickles we read but did not write: the MANO files and the
datasets' annotation files.

A pickle can call any importable callable, so `pickle.load` on a tampered file runs its code.
`RestrictedUnpickler` resolves a global only through an allow-list and refuses everything else
at `find_class`, naming what the file asked for. Each kind of file has its own list:

- `MANO_PICKLES`: numpy arrays, scipy.sparse CSC/CSR matrices and chumpy objects, the latter two
  received by stand-ins (no scipy or chumpy import) that `plain_arrays` turns into numpy arrays;
- `NUMPY_PICKLES`: numpy arrays in plain containers (ARCTIC's object .npy files, HOI4D's pickles).

Even allowed names are never handed the file's values as they are: `numpy.dtype`, `ndarray`,
`_reconstruct`, `scalar` and `_frombuffer` are received by stand-ins that rebuild each array
from a validated dtype descriptor (bool, integer, float, complex, bytes or text, a byte order;
never the flags a file's dtype state carries) and raw bytes of exactly the announced size. An
object array is only ever made from the unpickled Python objects of its pickled list, never
from bytes. After loading, one walk (each shared object visited once) bounds the nesting
depth, the expanded size (shared-reference bombs) and the bytes of all arrays; every refusal
is an `UnsafePickleError`, which the readers turn into an error naming the file.
"""

from __future__ import annotations

import codecs
import io
import pickle
import re
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

MAX_DEPTH = 100  # containers within containers
MAX_NODES = 5_000_000  # values, counting a shared one once per place it appears
MAX_ARRAY_BYTES = 4 << 30  # all arrays of one file together
MAX_DENSE_ELEMENTS = 1 << 27  # a scipy.sparse or chumpy value made dense


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle is malformed or would build something these readers refuse (a forged dtype,
    an object array from bytes, a size or depth beyond the bounds)."""


class RefusedGlobalError(UnsafePickleError):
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
        shape = _shape(st.get("_shape", st.get("shape")))
        if len(shape) != 2 or shape[0] * shape[1] > MAX_DENSE_ELEMENTS:
            raise UnsafePickleError(f"refusing a {self.sparse_format} matrix of shape {shape}")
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
        try:
            array = value.to_array()
        except pickle.UnpicklingError:
            raise
        except Exception as exc:  # a state that does not make an array: malformed, not a crash
            raise UnsafePickleError(
                f"a {type(value).__name__} state that makes no array ({type(exc).__name__}: {exc})"
            ) from None
        if array.size > MAX_DENSE_ELEMENTS:
            raise UnsafePickleError(f"refusing a {array.shape} array made from a {type(value).__name__}")
        return array
    if isinstance(value, dict):
        return {k: plain_arrays(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(plain_arrays(v) for v in value)
    return value


# =========================================================================== allow-lists


_DTYPE_SPEC = re.compile(r"^([<>|=]?)([biufcSUO])(\d*)$")
_SIZES = {"b": {1}, "i": {1, 2, 4, 8}, "u": {1, 2, 4, 8}, "f": {2, 4, 8, 16}, "c": {8, 16, 32}, "O": {4, 8}}
_MAX_TEXT_ITEM = 1 << 20


class DtypeStandIn:
    """Receives `numpy.dtype(spec, align, copy)` and its BUILD state; `real()` is the validated dtype.

    Only the byte order is taken from the state; flags, sizes, fields and subarrays a file
    states are never applied (a cleared object flag is how an object dtype is forged).
    """

    def __init__(self, spec=None, align=False, copy=True):
        match = _DTYPE_SPEC.match(spec) if isinstance(spec, str) else None
        if match is None:
            raise UnsafePickleError(
                f"refusing numpy dtype {_short(spec)}: only bool, integer, float, complex, bytes, text "
                "and (for pickled object lists) object dtypes are read"
            )
        order, self.kind, size = match.groups()
        self.size = int(size) if size else 0
        self.byteorder = order or "="
        if self.kind in _SIZES and self.size not in _SIZES[self.kind] and not (self.kind == "O" and self.size == 0):
            raise UnsafePickleError(f"refusing numpy dtype {spec!r}: no such {self.kind} size")
        if self.kind in "SU" and not 0 < self.size <= _MAX_TEXT_ITEM:
            raise UnsafePickleError(f"refusing numpy dtype {spec!r}: text items of 1 to {_MAX_TEXT_ITEM} only")

    def __setstate__(self, state):
        if not isinstance(state, tuple) or len(state) < 2:
            raise UnsafePickleError(f"refusing a numpy dtype state {_short(state)}")
        if state[1] not in ("<", ">", "|", "="):
            raise UnsafePickleError(f"refusing a numpy dtype byte order {_short(state[1])}")
        if len(state) >= 5 and any(part is not None for part in state[2:5]):
            raise UnsafePickleError("refusing a structured or subarray numpy dtype")
        self.byteorder = state[1]

    def real(self, allow_object: bool = False) -> np.dtype:
        if self.kind == "O":
            if not allow_object:
                raise UnsafePickleError("refusing an object array made from raw bytes (a forged dtype)")
            return np.dtype(object)
        dtype = np.dtype(f"{self.kind}{self.size}")
        return dtype if dtype.byteorder == "|" or self.byteorder == "|" else dtype.newbyteorder(self.byteorder)


def _real_dtype(value, allow_object: bool = False) -> np.dtype:
    if not isinstance(value, DtypeStandIn):
        raise UnsafePickleError(f"refusing {_short(value)} where a numpy dtype belongs")
    return value.real(allow_object)


def _shape(value) -> tuple[int, ...]:
    if isinstance(value, int) and not isinstance(value, bool):
        value = (value,)
    if (
        not isinstance(value, (tuple, list))
        or len(value) > 32
        or not all(isinstance(n, int) and not isinstance(n, bool) and 0 <= n for n in value)
    ):
        raise UnsafePickleError(f"refusing array shape {_short(value)}")
    return tuple(value)


def _raw_bytes(value) -> bytes:
    if isinstance(value, str):  # a Python 2 str, read as latin-1
        return value.encode("latin1")
    if isinstance(value, (bytes, bytearray)):
        return bytes(value)
    if isinstance(value, pickle.PickleBuffer):
        return bytes(value.raw())
    raise UnsafePickleError(f"refusing array data of type {type(value).__name__}")


def _from_bytes(raw, dtype: np.dtype, shape: tuple[int, ...], fortran: bool) -> np.ndarray:
    raw = _raw_bytes(raw)
    count = 1
    for n in shape:
        count *= n
    if count * dtype.itemsize != len(raw):
        raise UnsafePickleError(
            f"array data holds {len(raw)} bytes, its shape {shape} and dtype {dtype} need {count * dtype.itemsize}"
        )
    return np.frombuffer(raw, dtype=dtype).reshape(shape, order="F" if fortran else "C").copy(order="K")


class ArrayStandIn:
    """Receives `_reconstruct(ndarray, ...)` and its BUILD state; holds the rebuilt array as `array`."""

    array = None

    def __setstate__(self, state):
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise UnsafePickleError(f"refusing an array state {_short(state)}")
        shape, dtype, fortran, raw = state[-4:]
        shape, fortran = _shape(shape), bool(fortran)
        dtype = _real_dtype(dtype, allow_object=True)
        if dtype != np.dtype(object):
            self.array = _from_bytes(raw, dtype, shape, fortran)
            return
        if not isinstance(raw, list):  # an object array is made from the pickled objects, never from bytes
            raise UnsafePickleError("refusing an object array whose data is not a list of pickled objects")
        count = 1
        for n in shape:
            count *= n
        if count != len(raw):
            raise UnsafePickleError(f"object array of shape {shape} with {len(raw)} values")
        array = np.empty(count, dtype=object)
        for i, item in enumerate(raw):
            array[i] = item
        self.array = array.reshape(shape, order="F" if fortran else "C")


def _reconstruct(cls, shape, typecode):
    if cls is not ArrayStandIn:
        raise UnsafePickleError(f"refusing numpy _reconstruct of {_short(cls)}")
    return ArrayStandIn()


def _scalar(dtype, raw=None):
    dtype = _real_dtype(dtype)
    return _from_bytes(raw, dtype, (), False)[()]


def _frombuffer(buf, dtype, shape, order):
    if order not in ("C", "F"):
        raise UnsafePickleError(f"refusing array order {_short(order)}")
    return _from_bytes(buf, _real_dtype(dtype), _shape(shape), order == "F")


def _latin1_encode(text, encoding="utf-8", errors="strict"):
    if not isinstance(text, str) or str(encoding).lower().replace("_", "-") not in ("latin1", "latin-1"):
        raise UnsafePickleError(f"refusing _codecs.encode(..., {_short(encoding)})")
    return codecs.encode(text, "latin1")


def _reconstructor(cls, base, state):
    """copyreg._reconstructor for the stand-ins only (what Python 2 new-style objects pickle as)."""
    if base is not object or state is not None or not isinstance(cls, type):
        raise UnsafePickleError(f"refusing copy_reg._reconstructor({_short(cls)}, {_short(base)}, ...)")
    if not issubclass(cls, (ChumpyStandIn, SparseStandIn)) and cls is not object:
        raise UnsafePickleError(f"refusing copy_reg._reconstructor of {_short(cls)}")
    return object.__new__(cls)


def _short(value) -> str:
    text = repr(value) if isinstance(value, (str, bytes, int, float, bool, type(None))) else type(value).__name__
    return text if len(text) <= 60 else text[:57] + "..."


def _numpy_globals() -> dict:
    table = {("numpy", "ndarray"): ArrayStandIn, ("numpy", "dtype"): DtypeStandIn}
    for prefix in ("numpy.core", "numpy._core"):  # files written by Python 2 or numpy 1.x say numpy.core
        table[(f"{prefix}.multiarray", "_reconstruct")] = _reconstruct
        table[(f"{prefix}.multiarray", "scalar")] = _scalar
        table[(f"{prefix}.numeric", "_frombuffer")] = _frombuffer  # protocol-5 re-saves
    return table


def _empty_bytes(*args):
    if args:  # bytes(n) would allocate n bytes the file never held
        raise UnsafePickleError("refusing bytes(...) with arguments")
    return b""


_CONTAINERS = {
    # Python-3-written protocol-2 pickles spell bytes as _codecs.encode(str, 'latin1'), b"" as bytes().
    ("_codecs", "encode"): _latin1_encode,
    ("__builtin__", "bytes"): _empty_bytes,
    ("builtins", "bytes"): _empty_bytes,
    ("copy_reg", "_reconstructor"): _reconstructor,
    ("copyreg", "_reconstructor"): _reconstructor,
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
    """Unpickle `raw` (Python 2 or 3; Python 2 strings read as latin-1) admitting only `allow`.

    Raises:
        UnsafePickleError: a refused global or value, or bounds exceeded (nesting depth, expanded
            size, bytes of arrays); other exceptions for a file that is not a pickle at all.
    """
    try:
        value = RestrictedUnpickler(io.BytesIO(raw), allow, encoding="latin1").load()
    except RecursionError:
        raise UnsafePickleError(f"nested more than {MAX_DEPTH} levels deep") from None
    _check_bounds(value)
    return _convert(value, {})


_NODES = (dict, list, tuple, set, frozenset, ArrayStandIn, ChumpyStandIn, SparseStandIn, np.ndarray)


def _children(node) -> list:
    if isinstance(node, dict):
        return [*node.keys(), *node.values()]
    if isinstance(node, (list, tuple, set, frozenset)):
        return list(node)
    if isinstance(node, ArrayStandIn):
        if node.array is None:
            raise UnsafePickleError("an array without its data (no BUILD state)")
        return list(node.array.ravel(order="K")) if node.array.dtype == object else []
    if isinstance(node, (ChumpyStandIn, SparseStandIn)):
        return [getattr(node, "state", None)]
    return []


def _nbytes(node) -> int:
    array = node.array if isinstance(node, ArrayStandIn) else node
    return array.nbytes if isinstance(array, np.ndarray) and array.dtype != object else 0


def _check_bounds(root) -> None:
    """One iterative walk, each distinct object once: depth, expanded size, cycles and bytes bounded."""
    if not isinstance(root, _NODES):
        return
    sizes: dict[int, int] = {}  # id -> values under it, a shared one counted once per place
    on_path = {id(root)}
    total_bytes = _nbytes(root)
    stack = [(root, iter(_children(root)), 1)]
    while stack:
        node, it, size = stack[-1]
        pushed = False
        for child in it:
            if not isinstance(child, _NODES):
                size += 1
                continue
            key = id(child)
            if key in sizes:
                size += sizes[key]
            elif key in on_path:
                raise UnsafePickleError("refusing a pickle whose values contain themselves (a cycle)")
            elif len(stack) >= MAX_DEPTH:
                raise UnsafePickleError(f"nested more than {MAX_DEPTH} levels deep")
            else:
                total_bytes += _nbytes(child)
                if total_bytes > MAX_ARRAY_BYTES:
                    raise UnsafePickleError(f"arrays of more than {MAX_ARRAY_BYTES} bytes in all")
                stack[-1] = (node, it, size)
                on_path.add(key)
                stack.append((child, iter(_children(child)), 1))
                pushed = True
                break
            if size > MAX_NODES:
                raise UnsafePickleError(
                    f"more than {MAX_NODES} values once shared references are expanded (a reference bomb)"
                )
        if pushed:
            continue
        stack.pop()
        on_path.discard(id(node))
        sizes[id(node)] = size
        if stack:
            parent, parent_it, parent_size = stack[-1]
            if parent_size + size > MAX_NODES:
                raise UnsafePickleError(
                    f"more than {MAX_NODES} values once shared references are expanded (a reference bomb)"
                )
            stack[-1] = (parent, parent_it, parent_size + size)


def _convert(node, memo: dict):
    """The loaded value with every ArrayStandIn replaced by its array; each shared object once."""
    if not isinstance(node, _NODES):
        return node
    key = id(node)
    if key in memo:
        return memo[key]
    if isinstance(node, ArrayStandIn):
        array = node.array
        if array.dtype == object:
            flat = np.empty(array.size, dtype=object)
            for i, item in enumerate(array.ravel(order="C")):
                flat[i] = _convert(item, memo)
            array = flat.reshape(array.shape)
        out = array
    elif isinstance(node, dict):
        out = {_convert(k, memo): _convert(v, memo) for k, v in node.items()}
    elif isinstance(node, (list, tuple, set, frozenset)):
        out = type(node)(_convert(v, memo) for v in node)
    elif isinstance(node, (ChumpyStandIn, SparseStandIn)):
        if hasattr(node, "state"):
            node.state = _convert(node.state, memo)
        out = node
    else:
        out = node
    memo[key] = out
    return out
