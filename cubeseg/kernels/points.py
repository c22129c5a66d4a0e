"""The per-point kernels, compiled by numba (see :mod:`cubeseg.kernels` for who calls them).

Floating point follows the numpy expressions they replace bit for bit: numba does not fuse
multiply-adds unless asked (no ``fastmath``), and the sums run in numpy's order.
"""

import math

import numpy as np
from numba import njit, prange


@njit(cache=True, nogil=True)
def unpack(
    X, Y, Z, scale, offset, R, G, B, inten_in, e1_in, e2_in, x, y, z, rgb, inten, e1, e2
):  # pragma: no cover - compiled by numba
    """One pass over LAS point records (strided field views) into contiguous arrays.

    Optional inputs are given as empty arrays. ``rgb`` (2, 3, n) uint8 receives the high
    (``rgb[0]``) and low (``rgb[1]``) bytes of the 16-bit colour. Returns the largest colour
    value seen.
    """
    n = X.shape[0]
    has_rgb = R.shape[0] == n
    has_i = inten_in.shape[0] == n
    has_e1 = e1_in.shape[0] == n
    has_e2 = e2_in.shape[0] == n
    peak = 0
    for i in range(n):
        x[i] = X[i] * scale[0] + offset[0]  # laspy's X * scale + offset, bit for bit
        y[i] = Y[i] * scale[1] + offset[1]
        z[i] = Z[i] * scale[2] + offset[2]
        if has_rgb:
            r, g, b = R[i], G[i], B[i]
            rgb[0, 0, i] = r >> 8
            rgb[0, 1, i] = g >> 8
            rgb[0, 2, i] = b >> 8
            rgb[1, 0, i] = r & 0xFF
            rgb[1, 1, i] = g & 0xFF
            rgb[1, 2, i] = b & 0xFF
            peak = max(peak, r, g, b)
        if has_i:
            inten[i] = inten_in[i]
        if has_e1:
            e1[i] = e1_in[i]
        if has_e2:
            e2[i] = e2_in[i]
    return peak


@njit(cache=True, nogil=True, error_model="numpy")
def range_cos(x, y, z, r32, cos_polar):  # pragma: no cover - compiled by numba
    """range (float32) and z / range clipped to [-1, 1] (float64, NaN kept), in one pass."""
    for i in range(x.shape[0]):
        r = math.sqrt(x[i] * x[i] + y[i] * y[i] + z[i] * z[i])  # numpy's order, no FMA
        r32[i] = np.float32(r)
        c = z[i] / r
        if c > 1.0:
            c = 1.0
        elif c < -1.0:
            c = -1.0
        cos_polar[i] = c


@njit(cache=True, parallel=True, nogil=True)
def assign(
    x, y, z, valid, cos_a, sin_a, face_map, size, out_face, out_pixel
):  # pragma: no cover - compiled
    n = x.shape[0]
    for i in prange(n):
        out_face[i] = -1
        out_pixel[i] = -1
        if not valid[i]:
            continue
        xi = x[i]
        yi = y[i]
        xr = xi * cos_a + yi * sin_a
        yr = yi * cos_a - xi * sin_a
        zr = z[i]
        ax = abs(xr)
        ay = abs(yr)
        az = abs(zr)
        # first maximum: x before y before z; NaN fails every comparison -> skipped below
        if ax >= ay and ax >= az:
            m = ax
            full = 0 if xr > 0 else 1
        elif ay >= az:
            m = ay
            full = 2 if yr > 0 else 3
        else:
            m = az
            full = 4 if zr > 0 else 5
        if not (m > 0.0) or not (m < np.inf):
            continue
        f = face_map[full]
        if f < 0:
            continue
        inv = 1.0 / m
        if full == 0:  # px: right -y, up +z
            u = -yr * inv
            v = zr * inv
        elif full == 1:  # nx: right +y, up +z
            u = yr * inv
            v = zr * inv
        elif full == 2:  # py: right +x, up +z
            u = xr * inv
            v = zr * inv
        elif full == 3:  # ny: right -x, up +z
            u = -xr * inv
            v = zr * inv
        elif full == 4:  # pz: right +y, up +x
            u = yr * inv
            v = xr * inv
        else:  # nz: right -y, up +x
            u = -yr * inv
            v = xr * inv
        col = int(math.floor((u + 1.0) * 0.5 * size))
        row = int(math.floor((1.0 - v) * 0.5 * size))
        if col < 0:
            col = 0
        elif col >= size:
            col = size - 1
        if row < 0:
            row = 0
        elif row >= size:
            row = size - 1
        out_face[i] = f
        out_pixel[i] = row * size + col


@njit(cache=True, parallel=True, nogil=True)
def raster(
    face, pixel, rbits, start, n_faces, size, key, count, src, dst
):  # pragma: no cover - compiled
    # Nearest-point rasterisation of one chunk into ``key`` / ``count`` (F*S*S each).
    #
    # ``key[k] = (float32 bits of the range) << 32 | point index``: for non-negative finite
    # floats the bit pattern orders like the value, so the smallest key is the nearest point
    # and, among exact range ties, the lowest index -- one 8-byte compare-and-store per point
    # and no separate best-range array. One thread per face (prange over faces): a face's
    # pixels are written by one thread only, so no atomics are needed; each thread scans the
    # chunk's int8 face array. ``src`` (n, c) uint8 attributes of a point (colour, gt) are
    # copied to ``dst`` (F*S*S, c) when it becomes its pixel's winner (c may be 0).
    # Returns the number of points with a face in range but a pixel outside [0, npix).
    #
    # The raster is stored column-major per face (k = face * S * S + col * S + row): a TLS
    # sweeps vertical lines, so consecutive points fall in neighbouring rows of one column
    # and hit neighbouring memory instead of one cache line / page per point.
    n = face.shape[0]
    nc = src.shape[1]
    npix = size * size
    inv = 1.0 / size
    bad = 0
    for f in prange(n_faces):
        base = f * npix
        for i in range(n):
            if face[i] != f:
                continue
            b = rbits[i]
            if b >= 0x7F800000:  # negative, inf or NaN range: never enters an image
                continue
            p = pixel[i]
            if p < 0 or p >= npix:
                bad += 1
                continue
            row = int(p * inv)  # p // size without an integer division, corrected below
            if row * size > p:
                row -= 1
            elif (row + 1) * size <= p:
                row += 1
            k = base + (p - row * size) * size + row
            count[k] += 1
            kk = (np.uint64(b) << np.uint64(32)) | np.uint64(start + i)
            if kk < key[k]:
                key[k] = kk
                for c in range(nc):
                    dst[k, c] = src[i, c]
    return bad


@njit(cache=True, nogil=True)
def finish(key, count, n_faces, size, out_index, out_depth, out_count):  # pragma: no cover
    # Unpack the column-major keys into row-major (F, S, S) point index / depth / count.
    # In ``key.view(float32)`` element 2k+1 is the high word of key k, the range
    # (little-endian, checked by the caller).
    # Blocked transpose (32 x 32 tiles) so that neither side is walked with a large stride.
    halves = key.view(np.float32)
    tile = 32
    nt = (size + tile - 1) // tile
    for job in range(n_faces * nt):
        f = job // nt
        r0 = (job - f * nt) * tile
        r1 = min(r0 + tile, size)
        base = f * size * size
        for c0 in range(0, size, tile):
            c1 = min(c0 + tile, size)
            for col in range(c0, c1):
                for row in range(r0, r1):
                    k = base + col * size + row
                    kk = key[k]
                    out_count[f, row, col] = count[k]
                    if kk == 0xFFFFFFFFFFFFFFFF:
                        out_index[f, row, col] = -1
                        out_depth[f, row, col] = np.nan
                    else:
                        out_index[f, row, col] = np.int64(kk & np.uint64(0xFFFFFFFF))
                        out_depth[f, row, col] = halves[2 * k + 1]
