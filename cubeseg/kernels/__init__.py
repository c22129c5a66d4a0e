"""The per-point kernels of the spherical, cubemap and reproject stages (C, one implementation).

Eight loops over the points of a chunk, each one pass with no temporaries, written in C
(``cubeseg/kernels/_points.c``, the extension :mod:`cubeseg.kernels._points`, built by
``pip install``; see setup.py):

- :func:`unpack`: LAS point records -> contiguous x, y, z, colour bytes, intensity and
  ground truth (:mod:`cubeseg.io.las`);
- :func:`range_cos`: range and ``z / range``
  (:func:`cubeseg.projection.spherical.cartesian_to_spherical`);
- :func:`assign`: cube face and pixel of every point, parallel over points
  (:func:`cubeseg.projection.cubemap.project_to_faces`);
- :func:`raster`: nearest point per pixel, parallel over faces, and :func:`finish`: its keys
  to row-major images (:class:`cubeseg.projection.cubemap.FaceRaster`);
- :func:`gather`: one view's pixel probabilities onto its points, with the depth test,
  parallel over points (:func:`cubeseg.projection.reproject.reproject_probabilities`);
- :func:`count_keys` and :func:`place`: the two passes of a counting sort
  (:func:`cubeseg.pointcloud.arrays.grouped`).

The callers check the arguments' dtypes and shapes; the C functions check buffer sizes
again and raise ``ValueError`` rather than read or write out of bounds. The C functions
release the GIL; the three parallel kernels are split here into index or face ranges run on a
thread pool of :func:`get_num_threads` threads (default: the CPUs this process may use).
Results are bit for bit those of the numpy expressions they replace (built without FMA
contraction; tests/test_kernels.py).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from types import ModuleType
from typing import Any

import numpy as np

__all__ = [
    "unpack",
    "range_cos",
    "assign",
    "raster",
    "finish",
    "gather",
    "count_keys",
    "place",
    "copy_columns",
    "record_stats",
    "KDTree",
    "set_num_threads",
    "get_num_threads",
]

try:
    from cubeseg.kernels import _points
except ImportError as exc:  # pragma: no cover - an install whose build step failed
    _points = None
    _IMPORT_ERROR: ImportError | None = exc
else:
    _IMPORT_ERROR = None

_MIN_SPLIT = 1 << 16  # points below which splitting over threads costs more than it gains


def _cpus() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


_state: dict[str, Any] = {"threads": _cpus(), "pool": None}


def _forget_pool() -> None:
    # a forked child has none of the parent's threads: it starts its own pool when needed
    _state["pool"] = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def _c() -> ModuleType:
    if _points is None:  # pragma: no cover - an install whose build step failed
        raise ImportError(
            "cubeseg's C kernels (cubeseg.kernels._points, from cubeseg/kernels/_points.c) "
            "are not built in this installation; reinstall with a C compiler present "
            "(`pip install -e .` in the checkout, or `make env`; on Debian/Ubuntu "
            "`apt-get install gcc python3-dev`, in conda the `c-compiler` package) and read "
            f"the build's output for why it failed ({_IMPORT_ERROR})"
        )
    return _points


def set_num_threads(n: int) -> None:
    """Threads of the parallel kernels (:func:`assign`, :func:`raster`, :func:`gather`);
    at least 1."""
    n = max(1, int(n))
    if n != _state["threads"] and _state["pool"] is not None:
        _state["pool"].shutdown(wait=True)
        _state["pool"] = None
    _state["threads"] = n


def get_num_threads() -> int:
    """Threads of the parallel kernels."""
    return int(_state["threads"])


def _run_parts(fn: Callable[[int, int], Any], parts: list[tuple[int, int]]) -> list[Any]:
    """``fn(lo, hi)`` for every part: on the pool when there are several."""
    if len(parts) == 1:
        return [fn(*parts[0])]
    pool = _state["pool"]
    if pool is None:
        pool = _state["pool"] = ThreadPoolExecutor(
            _state["threads"], thread_name_prefix="cubeseg-kernel"
        )
    return list(pool.map(lambda p: fn(*p), parts))


def _split(n: int, parts: int) -> list[tuple[int, int]]:
    parts = max(1, min(parts, n))
    edges = [n * k // parts for k in range(parts + 1)]
    return [(edges[k], edges[k + 1]) for k in range(parts)]


def unpack(*args: np.ndarray) -> int:
    """LAS point records (strided field views) -> contiguous arrays, in one pass.

    ``unpack(X, Y, Z, scale, offset, R, G, B, inten_in, e1_in, e2_in, x, y, z, rgb, inten,
    e1, e2)``: optional inputs are given as empty arrays; ``rgb`` (2, 3, n) uint8 receives
    the high (``rgb[0]``) and low (``rgb[1]``) bytes of the 16-bit colour. Returns the
    largest colour value seen.
    """
    return int(_c().unpack(*args))


def range_cos(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, r32: np.ndarray, cos_polar: np.ndarray
) -> None:
    """range (float32) and ``z / range`` clipped to [-1, 1] (float64, NaN kept)."""
    _c().range_cos(x, y, z, r32, cos_polar)


def assign(
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    valid: np.ndarray,
    cos_a: float,
    sin_a: float,
    face_map: np.ndarray,
    size: int,
    out_face: np.ndarray,
    out_pixel: np.ndarray,
) -> None:
    """Face (int8) and pixel (int32) of every point; see ``cubemap.project_to_faces``."""
    c = _c()
    n = x.shape[0]
    parts = _split(n, _state["threads"] if n >= _MIN_SPLIT else 1)
    valid_u8 = valid.view(np.uint8)
    _run_parts(
        lambda lo, hi: c.assign(
            x, y, z, valid_u8, cos_a, sin_a, face_map, size, out_face, out_pixel, lo, hi
        ),
        parts,
    )


def raster(
    face: np.ndarray,
    pixel: np.ndarray,
    rbits: np.ndarray,
    start: int,
    n_faces: int,
    size: int,
    key: np.ndarray,
    count: np.ndarray,
    src: np.ndarray,
    dst: np.ndarray,
) -> int:
    """Nearest point per pixel of one chunk into ``key`` / ``count`` (F*S*S each).

    ``key[k] = (float32 bits of the range) << 32 | point index``, so the smallest key is
    the nearest point and, among exact range ties, the lowest index; the raster is stored
    column-major per face. ``src`` (n, c) uint8 attributes of a point are copied to ``dst``
    (F*S*S, c) when it becomes its pixel's winner (c may be 0). Returns the number of
    points with a face in range but a pixel outside [0, S*S).
    """
    c = _c()
    nc = src.shape[1]
    # one thread per range of faces: a face's pixels are written by one thread only
    parts = _split(n_faces, _state["threads"] if face.shape[0] >= _MIN_SPLIT else 1)
    bad = _run_parts(
        lambda lo, hi: c.raster(
            face, pixel, rbits, start, n_faces, size, key, count, src, nc, dst, lo, hi
        ),
        parts,
    )
    return int(sum(bad))


def finish(
    key: np.ndarray,
    count: np.ndarray,
    n_faces: int,
    size: int,
    out_index: np.ndarray,
    out_depth: np.ndarray,
    out_count: np.ndarray,
) -> None:
    """Column-major raster keys -> row-major (F, S, S) point index, depth and count."""
    _c().finish(key, count, n_faces, size, out_index, out_depth, out_count)


def gather(
    face: np.ndarray,
    pixel: np.ndarray,
    rng: np.ndarray,
    prob: np.ndarray,
    depth: np.ndarray | None,
    factor: float,
    face_pixels: int,
    prob_sum: np.ndarray,
    n_direct: np.ndarray,
    n_views: np.ndarray,
) -> int:
    """Add one view's pixel probabilities to its points (in place), one pass.

    ``face`` (n,) int8 (-1: on no written face), ``pixel`` (n,) int32, ``rng`` (n,) float64,
    ``prob`` and ``depth`` (F * face_pixels,) float32 (``depth`` None: no depth test),
    ``prob_sum`` (n,) float64, ``n_direct`` and ``n_views`` (n,) uint8. A point on a face
    counts in ``n_views``; it adds its pixel's probability to ``prob_sum`` and counts in
    ``n_direct`` when the probability is finite and (with ``depth``)
    ``rng <= float64(depth) * factor``. Returns the number of points whose face or pixel is
    out of range (those are skipped).
    """
    c = _c()
    n_faces = prob.shape[0] // face_pixels
    use = depth is not None
    dep = depth if use else np.empty(0, dtype=np.float32)
    n = face.shape[0]
    parts = _split(n, _state["threads"] if n >= _MIN_SPLIT else 1)

    def part(lo: int, hi: int) -> int:  # every point on its own: split by point ranges
        return int(c.gather(face[lo:hi], pixel[lo:hi], rng[lo:hi], prob, dep, float(factor),
                            int(use), n_faces, face_pixels, prob_sum[lo:hi], n_direct[lo:hi],
                            n_views[lo:hi]))  # fmt: skip

    return sum(_run_parts(part, parts))


def count_keys(keys: np.ndarray, counts: np.ndarray) -> int:
    """``counts[k] += 1`` for every key (``keys`` (n,) int64, ``counts`` int64, in place).
    Returns the number of keys outside ``[0, len(counts))``, which are skipped."""
    return int(_c().count_keys(keys, counts))


def place(
    items: np.ndarray, keys: np.ndarray, free: np.ndarray, end: np.ndarray, order: np.ndarray
) -> int:
    """``order[free[k]] = item; free[k] += 1`` for every item and its key, in the order given
    (``items`` and ``order`` int32 or int64 alike, ``keys`` (n,) int64, ``free`` and ``end``
    int64, one per key, ``free`` in place). Returns the number of items skipped: a key out of
    range, or a key whose room is full (``free[k]`` reached ``end[k]`` or ``len(order)``)."""
    if items.dtype != order.dtype or order.dtype not in (np.int32, np.int64):
        raise ValueError(f"items ({items.dtype}) and order ({order.dtype}): both int32 or int64")
    return int(_c().place(items, keys, free, end, order, order.dtype.itemsize))


def copy_columns(dst: np.ndarray, columns: list[tuple[int, np.ndarray, int, int, int]]) -> None:
    """Fill columns of a table of records from other tables, row by row on the kernels'
    threads: for every row ``i`` and every ``(dst_offset, src, src_offset, width, mask)``,
    ``dst[i, dst_offset : dst_offset + width] = src[i, src_offset : src_offset + width]``
    (one-byte columns ANDed with ``mask``). ``dst`` and each ``src``: C-contiguous (n, row
    bytes) uint8 with as many rows (a 1-D array of n items counts as (n, itemsize)); at
    most 16 columns; ``dst`` in place."""
    d = _rows(dst)
    n = d.shape[0]
    cols = []
    for dst_offset, src, src_offset, width, mask in columns:
        s_ = _rows(src)
        if s_.shape[0] != n:
            raise ValueError(f"copy_columns: {n} rows to fill from {s_.shape[0]}")
        cols.append((int(dst_offset), s_, s_.shape[1], int(src_offset), int(width), int(mask)))
    c = _c()

    def part(lo: int, hi: int) -> None:
        c.copy_columns(d[lo:hi], d.shape[1], hi - lo,
                       [(o, s_[lo:hi], st, so, w, m) for o, s_, st, so, w, m in cols])  # fmt: skip

    _run_parts(part, _split(n, _state["threads"] if n >= _MIN_SPLIT else 1) if n else [])


def _rows(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if not a.flags.c_contiguous:
        raise ValueError("copy_columns: the arrays must be C-contiguous")
    return a.view(np.uint8).reshape(a.shape[0], -1) if a.ndim == 1 else a.view(np.uint8)


def record_stats(records: np.ndarray) -> np.ndarray:
    """One pass over raw point records of formats 6-10 (C-contiguous (n, size) uint8, n >= 1):
    int64 ``[minX, maxX, minY, maxY, minZ, maxZ]`` of the raw coordinates, then the counts
    of the return numbers 0-15 (byte 14's low bits), then min and max of the class (byte
    16)."""
    rec = np.asarray(records)
    out = np.zeros(24, dtype=np.int64)
    _c().record_stats(rec, rec.shape[0], rec.shape[1], out)
    return out


class KDTree:
    """Exact k nearest neighbours among 3-D points (float64), built and queried on the kernels'
    threads.

    A k-d tree: each node splits its points near their median (that of a sample of at most
    63 of them) along the longest side of its box, down to leaves of at most ``leafsize``
    points; the points are sorted into tree order, so a node's points are contiguous in
    memory (``copy=False``: the caller's C-contiguous float64 array is sorted in place
    instead of a copy). :meth:`query` is exact: it returns the ``k`` smallest Euclidean
    distances (``sqrt(dx*dx + dy*dy + dz*dz)`` in float64, the sum in x, y, z order) with the
    points' indices; among points at the same distance which ones come first is not defined.
    """

    def __init__(self, points: np.ndarray, leafsize: int = 16, *, copy: bool = True) -> None:
        pts = np.array(points, dtype=np.float64, order="C", copy=True if copy else None)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
            raise ValueError(f"KDTree: expected (n >= 1, 3) points, got {pts.shape}")
        c = _c()
        n = self.n = int(pts.shape[0])
        self.leafsize = leaf = max(1, int(leafsize))
        # two levels more than a tree of exact medians needs: a node beyond them is a leaf
        levels = max(1, int(np.ceil(np.log2(max(1.0, n / leaf)))) + 2)
        self._split = np.zeros((1 << levels) - 1, dtype=np.float64)
        self._axis = np.zeros((1 << levels) - 1, dtype=np.int8)
        self._mid = np.zeros((1 << levels) - 1, dtype=np.int64)
        self._order = np.arange(n, dtype=np.int64)
        threads = _state["threads"] if n >= _MIN_SPLIT else 1
        top = int(np.ceil(np.log2(threads))) if threads > 1 else 0
        args = (pts, self._order, self._split, self._axis, self._mid, n, leaf)
        if top == 0:
            c.kd_build(*args, 0, 0, n, -1, 0)
        else:  # the top levels here, then each subtree below them on a thread of its own
            c.kd_build(*args, 0, 0, n, top, 0)
            nodes = [(0, 0, n)]
            for _ in range(top):
                nodes = [
                    child
                    for node, lo, hi in nodes
                    for child in (
                        [
                            (2 * node + 1, lo, int(self._mid[node])),
                            (2 * node + 2, int(self._mid[node]), hi),
                        ]
                        if hi - lo > leaf and node < self._split.size
                        else [(node, lo, hi)]
                    )
                ]
            _run_parts(lambda lo, hi: [c.kd_build(*args, node, a, b, -1, top)
                                       for node, a, b in nodes[lo:hi]],
                       _split(len(nodes), threads))  # fmt: skip
        self._tree = pts

    def query(self, points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` nearest points (1 <= k <= n) of each of ``points`` (m, 3): distances
        (m, k) float64 ascending and indices (m, k) int64 into the tree's points."""
        q = np.ascontiguousarray(points, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 3:
            raise ValueError(f"KDTree.query: expected (m, 3) points, got {q.shape}")
        k = int(k)
        if not 1 <= k <= self.n:
            raise ValueError(f"KDTree.query: k = {k}; expected 1 <= k <= {self.n}")
        m = q.shape[0]
        dist = np.empty((m, k), dtype=np.float64)
        index = np.empty((m, k), dtype=np.int64)
        c = _c()

        def part(lo: int, hi: int) -> None:
            c.kd_query(self._tree, self._order, self._split, self._axis, self._mid, self.n,
                       self.leafsize,
                       q[lo:hi], hi - lo, k, dist[lo:hi], index[lo:hi])  # fmt: skip

        _run_parts(part, _split(m, _state["threads"] if m >= 1024 else 1) if m else [])
        return dist, index
