"""Small whole-scan helpers on per-point arrays, in blocks of bounded memory."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar

import numpy as np

from cubeseg import kernels

__all__ = ["cell_range", "finite_rows", "grouped", "in_threads", "positions", "unique_inverse"]

_T = TypeVar("_T")
_R = TypeVar("_R")

#: Rows per block (bounds the ``(block, 3)`` temporaries).
_BLOCK = 1 << 20


def finite_rows(xyz: np.ndarray) -> np.ndarray:
    """``(N,)`` bool: the rows of ``xyz`` whose three coordinates are finite.

    The same as ``np.isfinite(xyz).all(axis=1)``, in blocks: no ``(N, 3)`` temporary (300 MB
    for 100 M points)."""
    out = np.empty(xyz.shape[0], dtype=bool)
    for s in range(0, xyz.shape[0], _BLOCK):
        out[s : s + _BLOCK] = np.isfinite(xyz[s : s + _BLOCK]).all(axis=1)
    return out


def cell_range(
    xyz: np.ndarray, size: float, rows: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray] | None:
    """The lowest and the highest cube ``(3,)`` int64 each, ``floor(xyz / size)``, over the
    rows flagged by ``rows`` (an ``(N,)`` mask; None: every row), in blocks (no ``(N, 3)``
    temporaries); None where no row is flagged."""
    lo = np.full(3, np.iinfo(np.int64).max)
    hi = np.full(3, np.iinfo(np.int64).min)
    for s in range(0, xyz.shape[0], _BLOCK):
        part = xyz[s : s + _BLOCK] if rows is None else xyz[s : s + _BLOCK][rows[s : s + _BLOCK]]
        if len(part):
            cells = np.floor(part / size).astype(np.int64)
            lo, hi = np.minimum(lo, cells.min(axis=0)), np.maximum(hi, cells.max(axis=0))
    return None if lo[0] > hi[0] else (lo, hi)


def unique_inverse(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(key, return_inverse=True)`` without the three more arrays of ``key``'s
    size that its inverse costs: the sorted distinct values and each key's rank among them
    (by ``searchsorted``)."""
    distinct = np.unique(key)
    return distinct, np.searchsorted(distinct, key)


def in_threads(fn: Callable[[_T], _R], items: Iterable[_T], threads: int) -> Iterator[_R]:
    """``fn(item)`` for each item, yielded in the items' order, computed by ``threads``
    threads (numpy's array operations release the GIL, so blocks run side by side).

    At most ``threads`` results wait or run ahead of the one the caller has, so memory is
    that of ``threads + 1`` blocks. An exception of ``fn`` reaches the caller at its item;
    the calls already started finish first. ``threads <= 1``: one call after the other, in
    the caller's thread.
    """
    if threads <= 1:
        yield from map(fn, items)
        return
    with ThreadPoolExecutor(threads, thread_name_prefix="cubeseg-blocks") as pool:
        pending: deque[Future[_R]] = deque()
        try:
            for item in items:
                pending.append(pool.submit(fn, item))
                if len(pending) > threads:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for f in pending:
                f.cancel()


def positions(mask: np.ndarray) -> np.ndarray:
    """``np.flatnonzero(mask)`` as int32 below 2**31 points, in blocks (no int64 copy)."""
    dtype = np.int32 if mask.size < 2**31 else np.int64
    parts = [(s + np.flatnonzero(mask[s : s + _BLOCK])).astype(dtype)
             for s in range(0, mask.size, _BLOCK)]  # fmt: skip
    return np.concatenate(parts) if parts else np.empty(0, dtype=dtype)


def grouped(
    blocks: Callable[[], Iterable[tuple[np.ndarray, np.ndarray]]], n_keys: int, dtype: Any
) -> tuple[np.ndarray, np.ndarray]:
    """Items grouped by key, a counting sort in two passes over blocks (the C kernels
    :func:`cubeseg.kernels.count_keys` and :func:`cubeseg.kernels.place`).

    ``blocks()`` yields ``(items, keys)`` pairs (keys in ``0 .. n_keys - 1``) and is called
    twice, so the keys need not be kept: memory is the result alone. Returns ``order``, the
    items key by key (in the order given within a key), as ``dtype``, and ``start``
    (``n_keys + 1``, int64): key ``k``'s items are ``order[start[k] : start[k + 1]]``."""
    counts = np.zeros(n_keys, dtype=np.int64)
    for _, keys in blocks():
        if kernels.count_keys(_keys(keys), counts):
            raise ValueError(f"grouped: a key outside 0 .. {n_keys - 1}")
    start = np.zeros(n_keys + 1, dtype=np.int64)
    np.cumsum(counts, out=start[1:])
    order = np.empty(int(start[-1]), dtype=dtype)
    free = start[:-1].copy()  # the next free position of each key
    for items, keys in blocks():
        its = np.ascontiguousarray(items, dtype=order.dtype)
        if kernels.place(its, _keys(keys), free, start[1:], order):
            raise ValueError("grouped: blocks() gave other keys the second time")
    if not np.array_equal(free, start[1:]):
        raise ValueError("grouped: blocks() gave fewer items the second time")
    return order, start


def _keys(keys: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(keys, dtype=np.int64)
