"""Zeroed gradient buffers that are cheap to get again (internal to ``terrainstudio.physics``).

The heights' gradient of the KKT-loss is dense ``(B, H, W)`` but has at most 4N non-zeros per
sample. A fresh buffer of that size is zero-filled lazily by the kernel, so only the touched pages
cost anything, but on a virtual machine the first touch of fresh memory is expensive (here ~11 us
per 4 KB page: a fresh (256, 256, 256) float32 buffer with ~3 touched pages per sample costs
0.031 ms per sample, more than the whole loss). So large buffers come from a small pool of
anonymous memory mappings that are recycled:

* a pooled buffer is handed out again only when nothing references it any more: its numpy array's
  reference count is back to the pool's own (every tensor, view or storage made from it keeps
  that array alive, so a buffer held as ``.grad``, or anywhere else, is never reused);
* before reuse the whole mapping is zeroed with ``madvise(MADV_DONTNEED)``: Linux then maps every
  page of a private anonymous mapping to zero again, whatever anyone wrote into it, and the
  call costs only what was populated. The touched pages fault back in from the process's own
  recently freed memory, several times cheaper than fresh memory.

Small buffers (under ``MIN_BYTES``), other platforms, or a pool whose buffers are all in use get a
plain ``numpy.zeros``. :func:`release` drops the free buffers.
"""

from __future__ import annotations

import mmap
import sys
import threading

import numpy as np

__all__ = ["zeros", "release", "MIN_BYTES", "MAX_BUFFERS"]

MIN_BYTES = 8 << 20  # smaller buffers come from the heap, which recycles them cheaply
MAX_BUFFERS = 4  # pooled mappings at most (free ones beyond are dropped)

_ENABLED = sys.platform.startswith("linux") and hasattr(mmap, "MADV_DONTNEED")
_lock = threading.Lock()


class _Entry:
    __slots__ = ("nbytes", "mm", "arr", "idle_refs")

    def __init__(self, nbytes: int):
        self.nbytes = nbytes
        self.mm = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
        self.arr = np.frombuffer(self.mm, np.uint8)
        self.idle_refs = sys.getrefcount(self.arr)  # the pool's own references: nothing else holds it

    def free(self) -> bool:
        return sys.getrefcount(self.arr) <= self.idle_refs


_pool: list[_Entry] = []


def zeros(shape, dtype) -> np.ndarray:
    """A zero-filled C-contiguous array of ``shape`` and ``dtype`` (see the module docstring)."""
    dtype = np.dtype(dtype)
    shape = tuple(int(s) for s in shape)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if not _ENABLED or nbytes < MIN_BYTES:
        return np.zeros(shape, dtype)
    with _lock:
        entry = next((e for e in _pool if e.nbytes == nbytes and e.free()), None)
        if entry is not None:
            entry.mm.madvise(mmap.MADV_DONTNEED)  # every page reads as zero again
        else:
            if len(_pool) >= MAX_BUFFERS:  # make room: drop a free buffer of another size
                spare = next((e for e in _pool if e.free()), None)
                if spare is None:
                    return np.zeros(shape, dtype)  # all pooled buffers are in use
                _pool.remove(spare)
            entry = _Entry(nbytes)
            _pool.append(entry)
        # the view keeps entry.arr referenced (busy) for as long as it, or anything made from it, lives
        return entry.arr.view(dtype).reshape(shape)


def release() -> int:
    """Drop the pooled buffers that nothing uses (their memory goes back); the number dropped."""
    with _lock:
        free = [e for e in _pool if e.free()]
        for e in free:
            _pool.remove(e)
        return len(free)
