"""Returning freed memory to the operating system between the stages of a job.

numpy takes the temporaries of block-wise loops (a few to some tens of MB each) from the C
heap, and glibc keeps what they freed in its heap instead of giving it back; Arrow keeps
what its Parquet reads freed in its own pool (mimalloc or jemalloc). For a 99 M-point scan,
measured with ``/proc/self/status`` before and after :func:`trim`: 0.6 GB stayed in the heap
after the views and the hidden points' neighbours, and 1.2 GB in Arrow's pool and the heap
after reading the ground Parquet, memory no array used; the next stage then started that
much higher. :func:`trim` gives such pages back; it costs milliseconds and changes no result.
Without glibc (macOS, musl) only Arrow's pool is released.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import sys

__all__ = ["trim"]


@functools.cache
def _malloc_trim() -> ctypes._CFuncPtr | None:  # type: ignore[name-defined]
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc.malloc_trim
    except (OSError, AttributeError):  # not glibc
        return None


def trim() -> None:
    """Give Arrow's pool's and the C heap's free pages back to the operating system
    (``pyarrow``'s ``release_unused`` when pyarrow is loaded, glibc ``malloc_trim``)."""
    pa = sys.modules.get("pyarrow")
    if pa is not None:
        pa.default_memory_pool().release_unused()
    f = _malloc_trim()
    if f is not None:
        f(0)
