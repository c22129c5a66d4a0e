"""Memory between the stages of a job: giving freed pages back, or keeping them for reuse.

numpy takes the temporaries of block-wise loops (a few to some tens of MB each) from the C
heap, and glibc keeps what they freed in its heap instead of giving it back; Arrow keeps
what its Parquet reads freed in its own pool (mimalloc or jemalloc). For a 99 M-point scan,
measured with ``/proc/self/status`` before and after :func:`trim`: 0.6 GB stayed in the heap
after the views and the hidden points' neighbours, and 1.2 GB in Arrow's pool and the heap
after reading the ground Parquet, memory no array used; the next stage then started that
much higher. :func:`trim` gives such pages back; it costs milliseconds and changes no result.

Giving pages back has a price: a page the process takes anew is zeroed by the kernel at its
first touch (about 0.35 s per GB on this project's machines). It costs far more when the
page is a transparent huge page, which numpy asks for every array of 4 MB and more
(``madvise(MADV_HUGEPAGE)``; the kernel's ``enabled`` and ``defrag`` are ``madvise`` there).
Most likely because these VMs report free memory to their host in 2 MB blocks (free page
reporting), the host takes those blocks back, and a huge page is such a block, so that its
first touch faults it back in from the host: filling 2 GB of fresh arrays took 18.6-20.1 s
that way and 0.7-0.8 s without (``benchmarks/bench_fresh_memory.py``; no compaction stall;
elsewhere the same advice can make a fault wait for the kernel to compact memory,
numpy/numpy#31590). The reprojection of 21.7 M points took 30.7-34.0 s with huge pages,
23.3-24.9 s without. The workflow therefore runs its jobs with :data:`JOB_ENVIRONMENT`.

glibc also maps every array above 32 MB (``M_MMAP_THRESHOLD``'s ceiling) on its own and
unmaps it when freed, so each whole-scan temporary costs fresh pages. :func:`keep_freed`
turns both off for a block of code, up to a budget: arrays come from the heap, what they
free is reused by the next ones, and :func:`trim` gives pages back only when more than the
budget is free. It saved 4-5 s of a 21.7 M-point reprojection while numpy asked for huge
pages, and makes no visible difference in the jobs' environment (docs/performance.md). The
budget bounds what is kept, so the peak of a large scan stays that of its live arrays plus
the budget at most.

Without glibc (macOS, musl) only Arrow's pool is released and :func:`keep_freed` does nothing.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import sys
from collections.abc import Iterator
from typing import Any

__all__ = ["JOB_ENVIRONMENT", "heap_free", "keep_freed", "keep_freed_memory", "trim"]

#: Environment variables the workflow gives its job processes (the Snakefile sets each one
#: the user has not set; jobs inherit them): ``NUMPY_MADVISE_HUGEPAGE=0``, numpy's documented
#: switch, so that numpy asks no transparent huge pages for its arrays, whose first touch
#: can cost 25 times a small page's (module docstring). Set it to 1 before running Snakemake
#: to have numpy's default back.
JOB_ENVIRONMENT: dict[str, str] = {"NUMPY_MADVISE_HUGEPAGE": "0"}

# glibc's mallopt parameters (malloc.h) and their documented defaults
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_MMAP_MAX = -1, -3, -4
_DEFAULTS = {_M_TRIM_THRESHOLD: 128 * 1024, _M_MMAP_THRESHOLD: 128 * 1024, _M_MMAP_MAX: 65536}

#: Bytes of free heap :func:`trim` leaves in place (set by :func:`keep_freed`; 0: none).
_keep = 0


_MALLINFO2_FIELDS = "arena ordblks smblks hblks hblkhd usmblks fsmblks uordblks fordblks keepcost"


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in _MALLINFO2_FIELDS.split()]


@functools.cache
def _libc() -> Any | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.malloc_trim, libc.mallopt  # noqa: B018 - glibc has both
    except (OSError, AttributeError):  # not glibc
        return None
    return libc


@functools.cache
def _mallinfo2() -> Any | None:
    libc = _libc()
    f = getattr(libc, "mallinfo2", None) if libc is not None else None  # glibc >= 2.33
    if f is not None:
        f.restype = _MallInfo2
    return f


def heap_free() -> int | None:
    """Bytes free in the C heap (glibc ``mallinfo2().fordblks``, all arenas; pages already
    given back by :func:`trim` included); None without."""
    f = _mallinfo2()
    return int(f().fordblks) if f is not None else None


def trim() -> None:
    """Give Arrow's pool's free pages back to the operating system (``pyarrow``'s
    ``release_unused`` when pyarrow is loaded) and the C heap's (glibc ``malloc_trim``),
    the heap's only when more than :func:`keep_freed`'s budget is free."""
    pa = sys.modules.get("pyarrow")
    if pa is not None:
        pa.default_memory_pool().release_unused()
    libc = _libc()
    if libc is None:
        return
    if _keep:
        free = heap_free()
        if free is not None and free <= _keep:
            return
    libc.malloc_trim(0)


def keep_freed_memory(mmap_threshold: int = 32 << 20, trim_threshold: int = 1 << 30) -> bool:
    """Make glibc's malloc keep freed memory for reuse instead of returning it to the OS.

    For a streaming job process (the ``spherical`` and ``cubemap`` rules): every chunk
    allocates tens of MB of fresh arrays. By default glibc hands blocks above its mmap
    threshold straight back to the kernel when they are freed, so each chunk page-faults
    fresh, zeroed pages again (measured on 20 M points: 60 k minor faults in the spherical
    stage, 26 k with this setting). A fresh page costs at least its zeroing, and far more
    when it waits for a huge page (module docstring).

    Call it once at the start of a job's process; it changes malloc for the whole process
    (memory stays with the process until it exits), so the library never calls it itself
    (:func:`keep_freed` is the form for one block of code, with a budget).
    Returns True when both settings were applied (glibc), False elsewhere.
    """
    libc = _libc()
    if libc is None:  # not glibc (e.g. musl has no mallopt)
        return False
    ok = libc.mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold)) == 1
    return bool(libc.mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)) == 1 and ok)


@contextlib.contextmanager
def keep_freed(budget: int) -> Iterator[None]:
    """Within the block, big arrays come from the C heap and up to ``budget`` bytes of freed
    pages stay in the process for the next arrays (module docstring).

    glibc: ``M_MMAP_MAX`` 0 (no array is mapped on its own), ``M_TRIM_THRESHOLD`` ``budget``
    (the heap's top is given back beyond it), and :func:`trim` leaves the heap alone while at
    most ``budget`` is free. On leaving, glibc's defaults come back and the heap is trimmed.
    Process-wide while it lasts, like any allocator setting; nests (the outer budget wins).
    Not for a process that called :func:`keep_freed_memory`: leaving restores glibc's
    defaults, not that function's settings.
    """
    global _keep
    libc = _libc()
    if libc is None or _keep or budget <= 0:
        yield
        return
    budget = min(int(budget), 2**31 - 1)  # mallopt takes an int
    libc.mallopt(_M_MMAP_MAX, 0)
    libc.mallopt(_M_TRIM_THRESHOLD, budget)
    _keep = budget
    try:
        yield
    finally:
        _keep = 0
        for param, value in _DEFAULTS.items():
            libc.mallopt(param, value)
        trim()
