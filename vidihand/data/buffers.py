"""Where a batch's feature bytes land: recycled host buffers, or shared memory in a worker.

A batch of 16 real segments is ~1 GB. A fresh allocation that large is a fresh `mmap`, and the
kernel zeroes every page on first touch, so reading into new memory costs a second pass over
the bytes (measured: fresh buffers deliver roughly half of what a reused buffer does on warm
files, benchmarks/cache_read.py). In the trainer's process the loader therefore recycles batch
buffers: a buffer is handed out again only once nothing but the pool references its storage
(the trainer dropped the batch and every view of it). In a DataLoader worker the buffer must be
shared memory instead, so the batch crosses to the trainer as a file descriptor, not a copy.
"""

from __future__ import annotations

import threading

import numpy as np
import torch
from torch.utils.data import get_worker_info


def _use_count(tensor: torch.Tensor) -> int | None:
    """References to the tensor's storage (tensors, views, numpy arrays); None if torch hides it."""
    counter = getattr(torch._C, "_storage_Use_Count", None)  # private, so guarded: no pool without it
    return None if counter is None else int(counter(tensor.untyped_storage()._cdata))


def shared_empty(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised tensor in shared memory (as torch's default_collate makes in workers)."""
    nbytes = int(np.prod(shape)) * torch.empty((), dtype=dtype).element_size()
    storage = torch.UntypedStorage._new_shared(nbytes)
    return torch.empty(0, dtype=dtype).set_(storage, 0, shape)


class BufferPool:
    """Reusable flat host buffers; `take(shape, dtype)` returns a view the caller owns.

    capacity bounds how many buffers the pool remembers: when the trainer keeps more batches
    alive than that, the pool forgets the oldest (they are freed when the trainer drops them).
    """

    def __init__(self, capacity: int = 8):
        self.capacity = max(1, int(capacity))
        self._buffers: list[tuple[torch.Tensor, int]] = []  # (flat buffer, its use count when idle)
        self._lock = threading.Lock()
        self.allocations = 0  # how many fresh buffers were made (for tests and benchmarks)

    def __getstate__(self):  # a pool is per process: a worker starts with an empty one
        return {"capacity": self.capacity, "allocations": 0}

    def __setstate__(self, state):
        self.__init__(state["capacity"])

    def take(self, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
        if get_worker_info() is not None:
            return shared_empty(shape, dtype)
        numel = int(np.prod(shape))
        with self._lock:  # the view is made under the lock, so no other thread can take it meanwhile
            idle = [
                (b.numel(), i)
                for i, (b, base) in enumerate(self._buffers)
                if b.dtype == dtype and b.numel() >= numel and _use_count(b) == base
            ]
            if idle:
                buffer = self._buffers[min(idle)[1]][0]
                return buffer[:numel].view(shape)
            buffer = torch.empty(numel, dtype=dtype)
            self.allocations += 1
            base = _use_count(buffer)
            if base is not None:
                self._buffers.append((buffer, base))
                if len(self._buffers) > self.capacity:
                    self._buffers.pop(0)
            return buffer.view(shape)
