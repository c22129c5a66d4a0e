"""The per-point kernels of the spherical and cubemap stages, and which implementation runs.

Two implementations give the same results bit for bit (tests/test_kernels.py):

- ``"c"``: the C extension :mod:`cubeseg._ckernels`, built by ``pip install`` when a C
  compiler is there (setup.py). The default: it starts in microseconds.
- ``"numba"``: :mod:`cubeseg._numba_kernels`, the fallback for installs without a compiler.
  As fast per point, but its first call in each process loads numba's registries
  (0.35-0.45 s measured on the project's 2-core VM), and every DAG stage is a new process.

``CUBESEG_KERNELS=c|numba|auto`` (environment, read at import) picks one; ``auto``
(default) takes C when it is built. :func:`use` switches at run time (tests).

The C kernels release the GIL. The two parallel ones (face assignment and rasterisation)
are split here into index or face ranges run on a thread pool of :func:`get_num_threads`
threads (default: the CPUs this process may use); :func:`set_num_threads` sets it, for the
numba kernels too.
"""

from __future__ import annotations

import logging
import os
import sys
from concurrent.futures import ThreadPoolExecutor
from types import ModuleType
from typing import Any

import numpy as np

from cubeseg.errors import ConfigError

__all__ = ["backend", "use", "set_num_threads", "get_num_threads"]

log = logging.getLogger(__name__)

try:
    from cubeseg import _ckernels as _c
except ImportError:  # pragma: no cover - exercised by installs without a compiler
    _c = None

_BACKENDS = ("auto", "c", "numba")
_MIN_SPLIT = 1 << 16  # points below which splitting over threads costs more than it gains


def _cpus() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


_state: dict[str, Any] = {"backend": "c", "threads": _cpus(), "pool": None}


def _forget_pool() -> None:
    # a forked child has none of the parent's threads: it starts its own pool when needed
    _state["pool"] = None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def use(name: str) -> str:
    """Select the kernels: ``"c"``, ``"numba"`` or ``"auto"``; returns the one in use.

    ``"c"`` raises :class:`~cubeseg.errors.ConfigError` when the extension is not built.
    """
    if name not in _BACKENDS:
        raise ConfigError(f"CUBESEG_KERNELS is {name!r}; expected one of {', '.join(_BACKENDS)}")
    if name == "c" and _c is None:
        raise ConfigError(
            "CUBESEG_KERNELS=c, but the C extension cubeseg._ckernels is not built: reinstall "
            "with a C compiler present (pip install -e . prints why the build failed), or "
            "use CUBESEG_KERNELS=numba"
        )
    chosen = "c" if (name == "c" or (name == "auto" and _c is not None)) else "numba"
    if chosen == "numba" and name == "auto":
        log.info("cubeseg._ckernels is not built; using the numba kernels (slower start-up)")
    _state["backend"] = chosen
    return chosen


def backend() -> str:
    """The kernels in use: ``"c"`` or ``"numba"``."""
    return str(_state["backend"])


def set_num_threads(n: int) -> None:
    """Threads of the parallel kernels (both implementations); at least 1."""
    n = max(1, int(n))
    if n != _state["threads"] and _state["pool"] is not None:
        _state["pool"].shutdown(wait=True)
        _state["pool"] = None
    _state["threads"] = n
    if "cubeseg._numba_kernels" in sys.modules:  # else _numba() applies it on first use
        _numba_threads(n)


def _numba_threads(n: int) -> None:
    import numba

    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))


def get_num_threads() -> int:
    """Threads of the parallel kernels."""
    return int(_state["threads"])


def _numba() -> ModuleType:
    if "cubeseg._numba_kernels" not in sys.modules:  # first use: numba is imported now
        from cubeseg import _numba_kernels  # noqa: F401

        _numba_threads(_state["threads"])
    return sys.modules["cubeseg._numba_kernels"]


def _run_parts(fn: Any, parts: list[tuple[int, int]]) -> list[Any]:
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


# --------------------------------------------------------------------------------------
# the kernels; arguments are checked by the callers (readers, spherical, cubemap)
# --------------------------------------------------------------------------------------


def unpack(*args: np.ndarray) -> int:
    """LAS point records -> contiguous arrays; see ``_numba_kernels._unpack_kernel``."""
    if _state["backend"] == "c":
        return int(_c.unpack(*args))
    return int(_numba()._unpack_kernel(*args))


def range_cos(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, r32: np.ndarray, cos_polar: np.ndarray
) -> None:
    """range (float32) and ``z / range`` clipped to [-1, 1] (float64, NaN kept)."""
    if _state["backend"] == "c":
        _c.range_cos(x, y, z, r32, cos_polar)
    else:
        _numba()._range_cos_kernel(x, y, z, r32, cos_polar)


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
    if _state["backend"] != "c":
        _numba()._assign_kernel(x, y, z, valid, cos_a, sin_a, face_map, size, out_face, out_pixel)
        return
    n = x.shape[0]
    parts = _split(n, _state["threads"] if n >= _MIN_SPLIT else 1)
    valid_u8 = valid.view(np.uint8)
    _run_parts(
        lambda lo, hi: _c.assign(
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
    """Nearest point per pixel of one chunk; returns the count of out-of-range pixels."""
    if _state["backend"] != "c":
        return int(
            _numba()._raster_kernel(face, pixel, rbits, start, n_faces, size, key, count, src, dst)
        )
    nc = src.shape[1]
    # one thread per range of faces: a face's pixels are written by one thread only
    parts = _split(n_faces, _state["threads"] if face.shape[0] >= _MIN_SPLIT else 1)
    bad = _run_parts(
        lambda lo, hi: _c.raster(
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
    if _state["backend"] == "c":
        _c.finish(key, count, n_faces, size, out_index, out_depth, out_count)
    else:
        _numba()._finish_kernel(
            key, key.view(np.float32), count, n_faces, size, out_index, out_depth, out_count
        )


use(os.environ.get("CUBESEG_KERNELS", "auto").strip().lower() or "auto")
