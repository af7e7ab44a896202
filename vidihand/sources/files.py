"""Safe readers for the pickled annotation files the datasets ship.

ARCTIC's `.npy` dicts are object arrays (a pickle inside an .npy header) and HOI4D's hand poses
are plain pickles; both hold only dicts of numpy arrays. `np.load(allow_pickle=True)` and
`pickle.load` would run any callable a tampered file names, so both are read with the
numpy-only allow-list of `vidihand.hands.unpickle`. Every failure is a `SourceError` naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cache_schema.storage import fetched, location
from vidihand.hands.unpickle import NUMPY_PICKLES, restricted_loads

from .base import SourceError


def _unpickle(raw: bytes, path: Path, what: str):
    try:
        return restricted_loads(raw, NUMPY_PICKLES)
    except Exception as exc:  # truncated, garbage, refused class
        raise SourceError(
            f"{path}: cannot read it as {what} ({type(exc).__name__}: {exc}); the file is "
            "corrupt or truncated — re-download or re-extract it"
        ) from None


def load_pickle(path: str | Path, what: str = "a pickle of numpy arrays"):
    """A pickle holding numpy arrays/dicts (e.g. an HOI4D hand pose), read with the allow-list.

    Args:
        path: the pickle.
        what: what the file should be, for the error message.
    """
    path = location(path)  # a local file, or an object (one GET)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SourceError(f"{path}: cannot read ({exc.strerror or exc}); check that it exists") from None
    return _unpickle(raw, path, what)


def load_npy(path: str | Path, what: str = "a NumPy .npy file"):
    """An .npy file; object arrays (np.save of a dict) are unpickled with the allow-list.

    A 0-d object array is unwrapped to the object it holds (what `np.load(...).item()` gives).

    Args:
        path: the .npy file.
        what: what the file should be, for the error message.
    """
    path = location(path)  # messages name it; an object is read from a copy on scratch, removed after
    try:
        with fetched(path) as local, open(local, "rb") as f:
            version = np.lib.format.read_magic(f)
            shape, fortran, dtype = (
                np.lib.format.read_array_header_1_0(f) if version == (1, 0) else np.lib.format.read_array_header_2_0(f)
            )
            if not dtype.hasobject:
                count = int(np.prod(shape))
                data = np.fromfile(f, dtype=dtype, count=count)
                if data.size != count:
                    raise SourceError(
                        f"{path}: holds {data.size} of the {count} values its header announces "
                        "(truncated); re-download or re-extract it"
                    )
                return data.reshape(shape, order="F" if fortran else "C")
            raw = f.read()
    except SourceError:
        raise
    except FileNotFoundError:
        raise SourceError(f"{path}: missing; re-extract the dataset archive that holds it") from None
    except Exception as exc:  # not an .npy at all, or a damaged header
        raise SourceError(f"{path}: not a valid .npy file ({type(exc).__name__}: {exc}); re-download it") from None
    value = _unpickle(raw, path, what)
    if isinstance(value, np.ndarray) and value.dtype == object and value.shape == ():
        return value.item()
    return value
