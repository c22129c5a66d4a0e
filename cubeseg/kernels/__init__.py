"""The per-point kernels of the spherical and cubemap stages (numba, one implementation).

Five loops over the points of a chunk, each one pass with no temporaries, compiled by numba
(:mod:`cubeseg.kernels.points`) and cached on disk (``cache=True``):

- ``unpack``: LAS point records -> contiguous x, y, z, colour bytes, intensity and ground
  truth (:mod:`cubeseg.io.readers`);
- ``range_cos``: range and ``z / range`` (:func:`cubeseg.projection.spherical.cartesian_to_spherical`);
- ``assign``: cube face and pixel of every point, parallel over points
  (:func:`cubeseg.projection.cubemap.project_to_faces`);
- ``raster``: nearest point per pixel, parallel over faces, and ``finish``: its keys to
  row-major images (:class:`cubeseg.projection.cubemap.FaceRaster`).

The callers check the arguments. numba is imported on the first use of a kernel, not when
this package is imported, so that the stages that import ``cubemap`` only for its stores
(``infer``, the report) do not pay numba's start-up. The first call in a fresh environment
compiles (about 10-30 s for all five); later processes load numba's cache.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "unpack",
    "range_cos",
    "assign",
    "raster",
    "finish",
    "set_num_threads",
    "get_num_threads",
]

_KERNELS = ("unpack", "range_cos", "assign", "raster", "finish")


def __getattr__(name: str) -> Any:
    if name in _KERNELS:  # first use: numba is imported now
        kernel = getattr(importlib.import_module("cubeseg.kernels.points"), name)
        globals()[name] = kernel
        return kernel
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def set_num_threads(n: int) -> None:
    """Threads of the parallel kernels (``assign``, ``raster``) called from this thread.

    At least 1 and at most numba's ``NUMBA_NUM_THREADS`` (default: the CPUs).
    """
    import numba

    numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))


def get_num_threads() -> int:
    """Threads of the parallel kernels called from this thread."""
    import numba

    return int(numba.get_num_threads())
