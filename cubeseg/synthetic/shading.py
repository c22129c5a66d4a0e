"""Colour, reflectance and labels of a ray's hit (numba).

:func:`shade` gives a hit on the terrain, a frustum (stem, pole, log) or a foliage clump
its colour (8-bit scale floats), NIR reflectance, ASPRS class, ``gt_label`` and
``tree_id``. Ground colour and light (crown shadows) come from the scene's ground raster
with finer hashed noise on top; bark from the material table :data:`MATERIALS` with
hashed texture; everything is lit by an ambient and a Lambert sun term.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from cubeseg.synthetic.noise import hash4, mix32, u01, vnoise2
from cubeseg.synthetic.scene import CLASS_GROUND, CLASS_HIGH_VEG, CLASS_LOW_VEG, VOL_CROWN
from cubeseg.synthetic.surfaces import (
    KIND_FRUSTUM,
    KIND_GROUND,
    frustum_row,
    terrain_grad,
    terrain_z,
)

__all__ = ["MATERIALS", "clamped_cell", "raster", "shade"]

# Bark colours (8-bit sRGB scale): ridge colour, furrow colour, texture frequency
# around (per m of arc) and along (per m) the stem, NIR reflectance.
# Rows: cedar, cypress, pine, grey pole, wooden pole, log.
MATERIALS = np.array(
    [
        [138, 86, 62, 78, 50, 38, 14.0, 0.9, 0.42],
        [128, 104, 86, 74, 60, 50, 20.0, 1.6, 0.40],
        [124, 90, 66, 56, 42, 34, 4.5, 2.8, 0.38],
        [128, 128, 124, 112, 112, 108, 1.0, 1.0, 0.60],
        [118, 90, 64, 96, 72, 52, 30.0, 0.5, 0.46],
        [112, 94, 76, 70, 58, 46, 10.0, 1.5, 0.40],
    ],
    dtype=np.float64,
)


@njit(cache=True, inline="always")
def clamped_cell(fx, fy, nx, ny):
    """Bilinear lookup set-up on an ``nx`` x ``ny`` grid at pixel coordinates (fx, fy),
    clamped to the edge: the lower-left cell ``(ix, iy)`` and the weights ``(ux, uy)``."""
    fx = min(max(fx, 0.0), nx - 1.001)
    fy = min(max(fy, 0.0), ny - 1.001)
    ix = int(fx)
    iy = int(fy)
    return ix, iy, fx - ix, fy - iy


@njit(cache=True)
def raster(x, y, GR, R2, ch):
    """Bilinear lookup of channel ch of raster R2 (ny, nx, c) at scene (x, y)."""
    fx = (x - GR[0]) / GR[2] - 0.5
    fy = (y - GR[1]) / GR[2] - 0.5
    ix, iy, ux, uy = clamped_cell(fx, fy, R2.shape[1], R2.shape[0])
    a = R2[iy, ix, ch] * (1 - ux) + R2[iy, ix + 1, ch] * ux
    b = R2[iy + 1, ix, ch] * (1 - ux) + R2[iy + 1, ix + 1, ch] * ux
    return a * (1 - uy) + b * uy


@njit(cache=True)
def _shade_ground(px, py, TW, TP, GC, GR, seed):
    """Colour, reflectance and normal of the terrain at (px, py)."""
    gx, gy = terrain_grad(px, py, TW, TP)
    nn = math.sqrt(gx * gx + gy * gy + 1.0)
    nx = -gx / nn
    ny = -gy / nn
    nz = 1.0 / nn
    fine = 0.78 + 0.44 * (
        0.6 * vnoise2(px / 0.06, py / 0.06, seed + 21)
        + 0.4 * vnoise2(px / 0.017, py / 0.017, seed + 22)
    )
    r = raster(px, py, GR, GC, 0) * fine
    g = raster(px, py, GR, GC, 1) * fine
    b = raster(px, py, GR, GC, 2) * fine
    return r, g, b, 0.3 * fine, nx, ny, nz


@njit(cache=True)
def _shade_frustum(px, py, pz, idx, FR, FI, TW, TP, MAT, seed):
    """Bark (or pole) colour, reflectance and normal of frustum ``idx`` at (px, py, pz)."""
    bx, by, bz, ax, ay, az, L, r0, r1 = frustum_row(FR, idx)
    k = (r1 - r0) / L
    qx = px - bx
    qy = py - by
    qz = pz - bz
    s = qx * ax + qy * ay + qz * az
    rx = qx - s * ax
    ry = qy - s * ay
    rz = qz - s * az
    rl = math.sqrt(rx * rx + ry * ry + rz * rz) + 1e-12
    nx = rx / rl - k * ax
    ny = ry / rl - k * ay
    nz = rz / rl - k * az
    nn = math.sqrt(nx * nx + ny * ny + nz * nz)
    nx /= nn
    ny /= nn
    nz /= nn
    # Reference frame around the axis for the bark texture.
    if abs(az) < 0.9:
        e1x, e1y, e1z = -ay, ax, 0.0
    else:
        e1x, e1y, e1z = 0.0, -az, ay
    el = math.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
    e1x /= el
    e1y /= el
    e1z /= el
    e2x = ay * e1z - az * e1y
    e2y = az * e1x - ax * e1z
    e2z = ax * e1y - ay * e1x
    theta = math.atan2(rx * e2x + ry * e2y + rz * e2z, rx * e1x + ry * e1y + rz * e1z)
    mat = FI[idx, 0]
    u = (theta + math.pi) * max(r0, 0.05) * MAT[mat, 6]
    w = s * MAT[mat, 7]
    sd = seed + 101 * (idx + 1)
    n1 = vnoise2(u, w, sd)
    n2 = vnoise2(2.7 * u + 13.1, 2.7 * w, sd + 1)
    tex = 0.62 * n1 + 0.38 * n2
    m = min(max((tex - 0.32) / 0.36, 0.0), 1.0)
    m = m * m * (3.0 - 2.0 * m)
    tint = 0.88 + 0.24 * u01(hash4(idx, 5, 5, seed))
    r = (MAT[mat, 3] + (MAT[mat, 0] - MAT[mat, 3]) * m) * tint
    g = (MAT[mat, 4] + (MAT[mat, 1] - MAT[mat, 4]) * m) * tint
    b = (MAT[mat, 5] + (MAT[mat, 2] - MAT[mat, 5]) * m) * tint
    # Moss and lichen near the base of some stems.
    hb = pz - terrain_z(px, py, TW, TP)
    if FI[idx, 2] == 1 and hb < 1.2:
        moss = vnoise2(u * 0.5, w * 2.0 + 7.0, sd + 9)
        mw = max(0.0, moss - 0.55) * 2.0 * (1.2 - hb) / 1.2
        r = r * (1 - mw) + 80.0 * mw
        g = g * (1 - mw) + 96.0 * mw
        b = b * (1 - mw) + 50.0 * mw
    return r, g, b, MAT[mat, 8] * (0.8 + 0.4 * m), nx, ny, nz


@njit(cache=True)
def _shade_clump(px, py, pz, cx, cy, cz, idx, VF, VI, seed, light):
    """Foliage colour, reflectance, normal, light, class and tree id of a clump of
    volume ``idx`` centred at (cx, cy, cz), hit at (px, py, pz)."""
    nx = px - cx
    ny = py - cy
    nz = pz - cz
    nn = math.sqrt(nx * nx + ny * ny + nz * nz) + 1e-12
    nx /= nn
    ny /= nn
    nz /= nn
    hc = hash4(np.int64(math.floor(cx * 100.0)), np.int64(math.floor(cy * 100.0)), idx, seed + 55)
    v1 = u01(hc)
    v2 = u01(mix32(hc ^ 0x1234567))
    if VI[idx, 1] == VOL_CROWN:
        qz = pz - VF[idx, 2]
        dead = v2 < 0.12
        if dead:
            r, g, b = 100.0 + 25 * v1, 78.0 + 18 * v1, 54.0 + 12 * v1
        else:
            r, g, b = 40.0 + 32 * v1, 66.0 + 36 * v1, 34.0 + 18 * v1
        # Upper crown is sunlit, lower crown shaded by the crowns around.
        frac = min(max(qz / VF[idx, 6], 0.0), 1.0)
        light = 0.55 + 0.45 * frac
        cls = CLASS_HIGH_VEG
        tid = VI[idx, 3]
        refl = 0.55 + 0.1 * v1
    else:
        if v2 < 0.18:
            r, g, b = 112.0 + 25 * v1, 92.0 + 15 * v1, 60.0 + 10 * v1
        else:
            r, g, b = 58.0 + 40 * v1, 90.0 + 35 * v1, 40.0 + 22 * v1
        cls = CLASS_LOW_VEG
        tid = 0
        refl = 0.5 + 0.1 * v1
    return r, g, b, refl, nx, ny, nz, light, cls, tid


@njit(cache=True)
def shade(ox, oy, oz, dx, dy, dz, t, kind, idx, cx, cy, cz, scene):
    """Colour (8-bit scale floats), NIR reflectance, class, gt_label, tree_id of a hit.

    ``kind, idx, cx, cy, cz`` as returned by :func:`cubeseg.synthetic.raycast.trace`;
    ``scene`` is :meth:`cubeseg.synthetic.packing.PackedScene.arrays`.
    """
    FR, FI, VF, VI, TW, TP, GC, GR, SUN, MAT, seed = scene
    px = ox + t * dx
    py = oy + t * dy
    pz = oz + t * dz
    light = raster(px, py, GR, GC, 3)
    if kind == KIND_GROUND:
        r, g, b, refl, nx, ny, nz = _shade_ground(px, py, TW, TP, GC, GR, seed)
        cls = CLASS_GROUND
        gt = 0
        tid = 0
    elif kind == KIND_FRUSTUM:
        r, g, b, refl, nx, ny, nz = _shade_frustum(px, py, pz, idx, FR, FI, TW, TP, MAT, seed)
        cls = FI[idx, 1]
        gt = FI[idx, 2]
        tid = FI[idx, 3]
    else:
        r, g, b, refl, nx, ny, nz, light, cls, tid = _shade_clump(
            px, py, pz, cx, cy, cz, idx, VF, VI, seed, light
        )
        gt = 0
    # Lighting: ambient + sun (Lambert) attenuated by the shadow/light map.
    ndl = nx * SUN[0] + ny * SUN[1] + nz * SUN[2]
    lam = 0.78 + 0.55 * max(ndl, 0.0) * light - 0.12 * (1.0 - light)
    r *= lam
    g *= lam
    b *= lam
    cosi = abs(nx * dx + ny * dy + nz * dz)
    refl = refl * (0.35 + 0.65 * cosi)
    return r, g, b, refl, cls, gt, tid
