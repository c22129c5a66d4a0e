"""Returning freed memory to the operating system between the stages of a job.

numpy takes the temporaries of block-wise loops (a few to some tens of MB each) from the C
heap, and glibc keeps what they freed in its heap instead of giving it back: after the views
and the hidden points' neighbours of a 99 M-point scan, 0.6 GB stayed in the process that no
array used (measured with ``/proc/self/status`` before and after :func:`trim`). The next
stage then starts that much higher. :func:`trim` asks glibc to give such pages back; it costs
milliseconds and changes no result. Elsewhere (macOS, musl) it does nothing.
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
    """Give the C heap's free pages back to the operating system (glibc ``malloc_trim``)."""
    f = _malloc_trim()
    if f is not None:
        f(0)
