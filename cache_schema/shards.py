"""Read one segment's feature shard straight into a batch buffer (one copy: page cache -> tensor).

`FeatureCache.read` goes through zarr's codec pipeline, which copies each inner chunk twice
and runs on zarr's single event-loop thread; measured on a 23 MB shard it delivers a fraction
of what a plain `read()` of the same file does (benchmarks/cache_read.py). For the layout the
feature cache writes without a codec — one shard per segment, inner chunks of one latent frame
`[1, C, 1, H, W]`, raw little-endian bytes, the shard index at the end (the zarr v3
`sharding_indexed` spec) — the inner chunks are, back to back, exactly the array in
`[F, C, H, W]` order. So we read them with `preadv` into a `[F, C, H, W]` buffer and hand the
caller the permuted `[C, F, H, W]` view. Any other layout (a codec, another chunking, a
big-endian host) falls back to `FeatureCache.read`, so the result is always the array zarr
would return; tests/test_loader.py checks the two agree bit for bit.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import zarr

from . import integrity
from .features import FEATURES, FeatureCache, parse_grid

EMPTY = 2**64 - 1  # index entry of an inner chunk that was never written (reads as fill_value)


def fast_layout(metadata: dict, channels: int, grid: str) -> bool:
    """True when the array's codecs are exactly the raw sharded layout this module can read."""
    f, h, w = parse_grid(grid)
    codecs = metadata.get("codecs") or []
    if sys.byteorder != "little" or len(codecs) != 1 or codecs[0].get("name") != "sharding_indexed":
        return False
    config = codecs[0].get("configuration", {})
    inner = config.get("codecs", [])
    index = config.get("index_codecs", [])
    return (
        list(config.get("chunk_shape", [])) == [1, channels, 1, h, w]
        and list(metadata["chunk_grid"]["configuration"]["chunk_shape"]) == [1, channels, f, h, w]
        and len(inner) == 1
        and inner[0].get("name") == "bytes"
        and inner[0].get("configuration", {}).get("endian", "little") == "little"
        and [c.get("name") for c in index] == ["bytes", "crc32c"]
        and config.get("index_location", "end") == "end"
        and metadata.get("chunk_key_encoding", {}).get("name") == "default"
        and metadata["chunk_key_encoding"].get("configuration", {}).get("separator", "/") == "/"
    )


def _crc32c(data: bytes) -> int:
    import google_crc32c  # zarr's own dependency for the crc32c codec

    return int(google_crc32c.value(data))


def pread_into(fd: int, buffer: memoryview, offset: int, where: str) -> None:
    """Fill `buffer` from file offset `offset`, looping over short reads."""
    done = 0
    while done < len(buffer):
        n = os.preadv(fd, [buffer[done:]], offset + done)
        if n == 0:
            raise OSError(
                f"{where}: file ends {len(buffer) - done} bytes early; the shard is truncated, "
                "re-extract this segment (remove its completion record and rerun extract)"
            )
        done += n


class ShardReader:
    """Reads rows of one `{grid}/{tap}` feature array into caller-owned `[F, C, H, W]` buffers."""

    def __init__(self, cache: FeatureCache, grid: str, tap: str):
        self.cache, self.grid, self.tap = cache, grid, tap
        array = zarr.open_array(cache.root / FEATURES / grid / tap, mode="r")
        self.shape = tuple(int(s) for s in array.shape[1:])  # (C, F, H, W)
        self.dtype = np.dtype(str(array.dtype))
        self.fill_value = array.fill_value
        self.fast = fast_layout(array.metadata.to_dict(), self.shape[0], grid)

    def read_into(self, row: int, out: np.ndarray) -> None:
        """One segment into `out` [F, C, H, W] (C-contiguous, this array's dtype)."""
        c, f, h, w = self.shape
        if out.shape != (f, c, h, w) or out.dtype != self.dtype or not out.flags.c_contiguous:
            raise ValueError(f"buffer {out.shape} {out.dtype} does not fit {(f, c, h, w)} {self.dtype}")
        if not self.fast:
            out[...] = self.cache.read(self.grid, self.tap, row).transpose(1, 0, 2, 3)
            return
        path = self.cache.shard_path(self.grid, self.tap, row)
        try:
            fd = os.open(path, os.O_RDONLY)
        except FileNotFoundError:  # never zeros: zarr would read a lost shard as its fill value
            integrity.require_shard(
                path, f"row {row} of {self.grid}/{self.tap}", "python -m pipeline run stage=extract"
            )
            raise
        try:
            self._read_shard(fd, out, str(path))
        finally:
            os.close(fd)

    def _read_shard(self, fd: int, out: np.ndarray, where: str) -> None:
        f = out.shape[0]
        chunk_bytes = out[0].nbytes
        index_bytes = 16 * f + 4  # (offset, nbytes) uint64 per inner chunk, then crc32c
        size = os.fstat(fd).st_size
        if size < index_bytes:
            raise OSError(f"{where}: {size} bytes is too short for a shard of {f} chunks; re-extract this segment")
        raw_index = os.pread(fd, index_bytes, size - index_bytes)
        if _crc32c(raw_index[:-4]) != int.from_bytes(raw_index[-4:], "little"):
            raise OSError(f"{where}: shard index checksum mismatch (damaged file); re-extract this segment")
        index = np.frombuffer(raw_index[:-4], dtype="<u8").reshape(f, 2)
        flat = memoryview(out.reshape(-1).view(np.uint8))
        offsets, sizes = index[:, 0].astype(object), index[:, 1].astype(object)
        written = [i for i in range(f) if not (offsets[i] == EMPTY and sizes[i] == EMPTY)]
        if any(sizes[i] != chunk_bytes for i in written):
            raise OSError(
                f"{where}: inner chunks of {sorted(set(sizes[i] for i in written))} bytes, expected "
                f"{chunk_bytes}; the shard does not match the array's metadata"
            )
        contiguous = written == list(range(f)) and all(offsets[i] == offsets[0] + i * chunk_bytes for i in range(f))
        if contiguous:  # the usual case: one syscall for the whole segment
            pread_into(fd, flat, int(offsets[0]), where)
            return
        for i in range(f):
            if i in written:
                pread_into(fd, flat[i * chunk_bytes : (i + 1) * chunk_bytes], int(offsets[i]), where)
            else:
                out[i] = self.fill_value
