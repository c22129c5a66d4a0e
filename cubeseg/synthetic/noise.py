"""Hashes and value noise for the ray-casting kernels (numba).

Every random-looking quantity inside the kernels is a hash of integer coordinates, the
object number, the ray number and the seed, so results do not depend on the number of
threads or on how rays are split into chunks.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["M32", "fbm2", "gauss", "hash4", "mix32", "u01", "vnoise2"]

M32 = 0xFFFFFFFF
INV32 = 1.0 / 4294967296.0


@njit(cache=True, inline="always")
def mix32(x):
    """A 32-bit integer finaliser (avalanche) of ``x``."""
    x = x & M32
    x ^= x >> 16
    x = (x * 0x7FEB352D) & M32
    x ^= x >> 15
    x = (x * 0x5BD1E995) & M32
    x ^= x >> 16
    return x


@njit(cache=True, inline="always")
def hash4(a, b, c, seed):
    """A 32-bit hash of three integers and a seed."""
    h = mix32(seed + 0x9E3779B9)
    h = mix32(h ^ ((a + 0x68E31DA4) & M32))
    h = mix32(h ^ ((b + 0x1B56C4E9) & M32))
    h = mix32(h ^ ((c + 0x2A7F3C51) & M32))
    return h


@njit(cache=True, inline="always")
def u01(h):
    """A 32-bit hash as a number in (0, 1)."""
    return (h + 0.5) * INV32


@njit(cache=True)
def vnoise2(x, y, seed):
    """Smooth 2D value noise in (0, 1) on the unit integer lattice."""
    ix = math.floor(x)
    iy = math.floor(y)
    fx = x - ix
    fy = y - iy
    ix = np.int64(ix)
    iy = np.int64(iy)
    sx = fx * fx * (3.0 - 2.0 * fx)
    sy = fy * fy * (3.0 - 2.0 * fy)
    a = u01(hash4(ix, iy, 0, seed))
    b = u01(hash4(ix + 1, iy, 0, seed))
    c = u01(hash4(ix, iy + 1, 0, seed))
    d = u01(hash4(ix + 1, iy + 1, 0, seed))
    return (a + (b - a) * sx) + ((c + (d - c) * sx) - (a + (b - a) * sx)) * sy


@njit(cache=True)
def fbm2(x, y, seed):
    """Two octaves of :func:`vnoise2`."""
    return 0.65 * vnoise2(x, y, seed) + 0.35 * vnoise2(2.03 * x + 5.3, 2.03 * y + 1.7, seed + 1)


@njit(cache=True)
def gauss(ray_id, seed):
    """A standard normal draw for ray ``ray_id`` (Box-Muller on two hashes)."""
    h1 = hash4(ray_id & M32, ray_id >> 32, 7, seed)
    h2 = hash4(ray_id & M32, ray_id >> 32, 11, seed)
    u1 = u01(h1)
    u2 = u01(h2)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)
