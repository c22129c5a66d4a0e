"""Numba ray-casting kernels for the procedural forest scenes.

The scene is packed into flat numpy arrays by :func:`pack_scene`:

* solid *frusta* (tapered cylinders): stems, poles and fallen logs, hit analytically;
* porous *volumes*: conifer crowns (cones) and shrubs (domes), marched in small steps,
  a sample being foliage when it falls inside a clump of a hashed 3D cell pattern, so
  that stems behind crowns are partly visible through gaps;
* the terrain height field (plane + cosine waves), hit by Lipschitz sphere tracing and
  Newton refinement;
* colour rasters of the ground (soil, litter, moss, crown shadows) and a light map.

Culling: every object has a bounding circle in the horizontal plane and a z range.
:func:`cull_table` turns them into azimuth intervals, horizontal near/far distances and
relative z ranges seen from one sensor origin, sorted by near distance. A kernel keeps,
per azimuth column (scanner) or image column (camera), only the objects whose azimuth
interval covers the column, and per ray skips objects whose z range the ray misses and
stops as soon as the nearest hit is closer than the next object's near distance.

Every random-looking quantity inside the kernels is a hash of integer coordinates, the
object number, the ray number and the seed, so results do not depend on the number of
threads or on how rays are split into chunks.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from cubeseg.synthetic.scene import (
    CLASS_GROUND,
    CLASS_HIGH_VEG,
    CLASS_LOW_VEG,
    CLASS_POLE,
    MAT_LOG,
    SHAPE_CONE,
    SHAPE_ELLIPSOID,
    VOL_CROWN,
    VOL_SHRUB,
    Scene,
    terrain_height,
)

__all__ = ["pack_scene", "cull_table", "scan_columns", "render_image"]

KIND_NONE, KIND_GROUND, KIND_FRUSTUM, KIND_VOLUME = 0, 1, 2, 3
M32 = 0xFFFFFFFF
INV32 = 1.0 / 4294967296.0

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


# ----------------------------------------------------------------------------- hashing
@njit(cache=True, inline="always")
def _mix32(x):
    x = x & M32
    x ^= x >> 16
    x = (x * 0x7FEB352D) & M32
    x ^= x >> 15
    x = (x * 0x5BD1E995) & M32
    x ^= x >> 16
    return x


@njit(cache=True, inline="always")
def _hash4(a, b, c, seed):
    h = _mix32(seed + 0x9E3779B9)
    h = _mix32(h ^ ((a + 0x68E31DA4) & M32))
    h = _mix32(h ^ ((b + 0x1B56C4E9) & M32))
    h = _mix32(h ^ ((c + 0x2A7F3C51) & M32))
    return h


@njit(cache=True, inline="always")
def _u01(h):
    return (h + 0.5) * INV32


@njit(cache=True)
def _vnoise2(x, y, seed):
    ix = math.floor(x)
    iy = math.floor(y)
    fx = x - ix
    fy = y - iy
    ix = np.int64(ix)
    iy = np.int64(iy)
    sx = fx * fx * (3.0 - 2.0 * fx)
    sy = fy * fy * (3.0 - 2.0 * fy)
    a = _u01(_hash4(ix, iy, 0, seed))
    b = _u01(_hash4(ix + 1, iy, 0, seed))
    c = _u01(_hash4(ix, iy + 1, 0, seed))
    d = _u01(_hash4(ix + 1, iy + 1, 0, seed))
    return (a + (b - a) * sx) + ((c + (d - c) * sx) - (a + (b - a) * sx)) * sy


@njit(cache=True)
def _gauss(ray_id, seed):
    h1 = _hash4(ray_id & M32, ray_id >> 32, 7, seed)
    h2 = _hash4(ray_id & M32, ray_id >> 32, 11, seed)
    u1 = _u01(h1)
    u2 = _u01(h2)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


# ----------------------------------------------------------------------------- terrain
@njit(cache=True)
def _terrain(x, y, TW, TP):
    z = TP[0] * x + TP[1] * y - TP[2]
    for k in range(TW.shape[0]):
        z += TW[k, 0] * math.cos(TW[k, 1] * x + TW[k, 2] * y + TW[k, 3])
    return z


@njit(cache=True)
def _terrain_grad(x, y, TW, TP):
    gx = TP[0]
    gy = TP[1]
    for k in range(TW.shape[0]):
        s = -TW[k, 0] * math.sin(TW[k, 1] * x + TW[k, 2] * y + TW[k, 3])
        gx += s * TW[k, 1]
        gy += s * TW[k, 2]
    return gx, gy


@njit(cache=True)
def _hit_terrain(ox, oy, oz, dx, dy, dz, t_max, TW, TP, t_min):
    """Nearest t in (t_min, t_max) where the ray meets the terrain, or -1.

    ``t_min`` must be a known lower bound of the first crossing (0 when unknown).

    The ray height above the terrain plane is linear in t, l(t) = l0 + l1 t, and the
    waves stay within +-A (TP[4]), so a hit can only lie where -A <= l(t) <= A. Inside
    that band the ray is sphere-traced with the waves' Lipschitz bound TP[3] and the
    hit refined by Newton steps.
    """
    A = TP[4]
    l0 = oz - (TP[0] * ox + TP[1] * oy - TP[2])
    l1 = dz - (TP[0] * dx + TP[1] * dy)
    t = 0.0
    if l0 > A:
        if l1 >= 0.0:
            return -1.0
        t = (l0 - A) / (-l1)
    t = max(t, t_min)
    if t >= t_max:
        return -1.0
    hz = math.sqrt(dx * dx + dy * dy)
    rate = TP[3] * hz + max(-l1, 0.0)
    if rate <= 1e-12:
        return -1.0
    f_try = 0.4
    t_prev = t
    r_prev = 0.0
    step_len = 0.0
    omega = 1.6  # over-relaxed sphere tracing, falls back to plain steps on failure
    for _ in range(400):
        px = ox + t * dx
        py = oy + t * dy
        f = oz + t * dz - _terrain(px, py, TW, TP)
        r = f / rate
        if omega > 1.0 and step_len > 0.0 and (f <= 0.0 or r + r_prev < step_len):
            # The relaxed step may have skipped a crossing: redo it as a safe step.
            omega = 1.0
            t = t_prev + r_prev
            step_len = 0.0
            continue
        if f <= 0.0:
            # Stepped just through the surface (minimum step): bisect [t_prev, t].
            lo = t_prev
            hi = t
            for _k in range(30):
                mid = 0.5 * (lo + hi)
                if oz + mid * dz - _terrain(ox + mid * dx, oy + mid * dy, TW, TP) > 0.0:
                    lo = mid
                else:
                    hi = mid
            return hi if hi < t_max else -1.0
        if f < f_try:
            # Newton on f(t) = z(t) - h(x(t), y(t)) from the safe point t.
            tn = t
            ok = False
            for _k in range(10):
                px = ox + tn * dx
                py = oy + tn * dy
                fn = oz + tn * dz - _terrain(px, py, TW, TP)
                gx, gy = _terrain_grad(px, py, TW, TP)
                df = dz - gx * dx - gy * dy
                if df > -1e-6:
                    break
                step = fn / df
                tn = tn - step
                if tn < t - 1e-9:
                    break
                if abs(step) < 1e-6:
                    ok = True
                    break
            if ok and tn - t <= 3.0 * r + 0.25:
                # Accept the root only if the ray stays above the terrain before it.
                for q in range(1, 4):
                    tq = t + (tn - t) * q / 4.0
                    if oz + tq * dz - _terrain(ox + tq * dx, oy + tq * dy, TW, TP) <= 0.0:
                        ok = False
                        break
                if ok:
                    if tn >= t_max:
                        return -1.0
                    return max(tn, 1e-6)
            if f < 1e-4:
                return t if t < t_max else -1.0
            f_try = 0.5 * f
        if l1 >= 0.0 and l0 + l1 * t > A:
            return -1.0
        t_prev = t
        r_prev = r
        # The minimum step gets past grazing contacts where sphere tracing stalls.
        step_len = max(omega * r, 0.004 + 2e-4 * t)
        t += step_len
        if t >= t_max:
            # A relaxed last step may overshoot t_max past a crossing: check it safely.
            if omega > 1.0 and t_prev + r < t_max:
                omega = 1.0
                t = t_prev + r
                step_len = 0.0
                continue
            return -1.0
    return -1.0


# ----------------------------------------------------------------------------- frusta
@njit(cache=True)
def _hit_frustum(ox, oy, oz, dx, dy, dz, FR, i, t_max):
    bx = FR[i, 0]
    by = FR[i, 1]
    bz = FR[i, 2]
    ax = FR[i, 3]
    ay = FR[i, 4]
    az = FR[i, 5]
    L = FR[i, 6]
    r0 = FR[i, 7]
    r1 = FR[i, 8]
    k = (r1 - r0) / L
    wx = ox - bx
    wy = oy - by
    wz = oz - bz
    da = dx * ax + dy * ay + dz * az
    wa = wx * ax + wy * ay + wz * az
    wd = wx * dx + wy * dy + wz * dz
    ww = wx * wx + wy * wy + wz * wz
    rw = r0 + k * wa
    A = 1.0 - da * da - k * k * da * da
    B = 2.0 * (wd - wa * da - k * da * rw)
    C = ww - wa * wa - rw * rw
    best = -1.0
    if abs(A) < 1e-12:
        if abs(B) < 1e-12:
            return -1.0
        t = -C / B
        s = wa + t * da
        if t > 1e-6 and t < t_max and s >= 0.0 and s <= L and r0 + k * s >= 0.0:
            return t
        return -1.0
    disc = B * B - 4.0 * A * C
    if disc < 0.0:
        return -1.0
    sq = math.sqrt(disc)
    t1 = (-B - sq) / (2.0 * A)
    t2 = (-B + sq) / (2.0 * A)
    if t1 > t2:
        t1, t2 = t2, t1
    for t in (t1, t2):
        if t > 1e-6 and t < t_max:
            s = wa + t * da
            if s >= 0.0 and s <= L and r0 + k * s >= 0.0:
                best = t
                break
    return best


# ----------------------------------------------------------------------------- volumes
@njit(cache=True)
def _vol_radius(VF, VI, v, s):
    L = VF[v, 6]
    R = VF[v, 7]
    f = s / L
    if f < 0.0 or f > 1.0:
        return -1.0
    if VI[v, 0] == SHAPE_CONE:
        return R * (1.0 - f)
    g = 1.6 * f - 0.6
    return R * math.sqrt(max(0.0, 1.0 - g * g))


@njit(cache=True)
def _clump(ix, iy, iz, VF, VI, v, seed):
    """Clump of foliage cell (ix, iy, iz) of volume v: (present, cx, cy, cz, radius).

    A cell holds a clump when its centre lies inside the volume's shape and its hash
    passes the occupancy probability (denser towards the crown surface and at the
    branch whorls); the clump is a sphere inside the cell at a hashed offset.
    """
    cell = VF[v, 8]
    gx = VF[v, 10]
    gy = VF[v, 11]
    gz = VF[v, 12]
    qx = (ix + 0.5) * cell + gx - VF[v, 0]
    qy = (iy + 0.5) * cell + gy - VF[v, 1]
    qz = (iz + 0.5) * cell + gz - VF[v, 2]
    s = qx * VF[v, 3] + qy * VF[v, 4] + qz * VF[v, 5]
    rr = _vol_radius(VF, VI, v, s)
    if rr <= 0.0:
        return False, 0.0, 0.0, 0.0, 0.0
    rad2 = qx * qx + qy * qy + qz * qz - s * s
    if rad2 >= rr * rr:
        return False, 0.0, 0.0, 0.0, 0.0
    frac2 = max(rad2, 0.0) / (rr * rr)
    dens = VF[v, 9]
    if VI[v, 1] == VOL_CROWN:
        whorl = 0.6 + 0.4 * math.cos(2.0 * math.pi * s / 0.7)
        p_occ = dens * (0.15 + 0.85 * frac2) * whorl
    else:
        p_occ = dens * (0.55 + 0.45 * math.sqrt(frac2))
    h = _hash4(ix, iy, iz, seed + v * 7919)
    if _u01(h) >= p_occ:
        return False, 0.0, 0.0, 0.0, 0.0
    h2 = _mix32(h ^ 0x51ED27)
    h3 = _mix32(h2 ^ 0x3C6EF3)
    h4 = _mix32(h3 ^ 0x2545F4)
    h5 = _mix32(h4 ^ 0x7A3B11)
    rbf = 0.3 + 0.18 * _u01(h4)
    off = 0.49 - rbf
    cx = (ix + 0.5 + off * (2.0 * _u01(h2) - 1.0)) * cell + gx
    cy = (iy + 0.5 + off * (2.0 * _u01(h3) - 1.0)) * cell + gy
    cz = (iz + 0.5 + off * (2.0 * _u01(h5) - 1.0)) * cell + gz
    return True, cx, cy, cz, rbf * cell


@njit(cache=True)
def _interval(ox, oy, oz, dx, dy, dz, VF, VI, v, t_max):
    """Ray interval inside the bounding solid of volume v (cone or cylinder), or (1, -1)."""
    wx = ox - VF[v, 0]
    wy = oy - VF[v, 1]
    wz = oz - VF[v, 2]
    ax = VF[v, 3]
    ay = VF[v, 4]
    az = VF[v, 5]
    L = VF[v, 6]
    R = VF[v, 7]
    da = dx * ax + dy * ay + dz * az
    wa = wx * ax + wy * ay + wz * az
    wd = wx * dx + wy * dy + wz * dz
    ww = wx * wx + wy * wy + wz * wz
    # Slab 0 <= s <= L.
    if abs(da) > 1e-12:
        s_lo = -wa / da
        s_hi = (L - wa) / da
        if s_lo > s_hi:
            s_lo, s_hi = s_hi, s_lo
    elif wa < 0.0 or wa > L:
        return 1.0, -1.0
    else:
        s_lo = -1e30
        s_hi = 1e30
    k = -R / L if VI[v, 0] == SHAPE_CONE else 0.0
    rw = R + k * wa
    A = 1.0 - da * da - k * k * da * da
    B = 2.0 * (wd - wa * da - k * da * rw)
    C = ww - wa * wa - rw * rw
    if abs(A) < 1e-12:
        if abs(B) < 1e-12:
            if C > 0.0:
                return 1.0, -1.0
            t_lo, t_hi = s_lo, s_hi
        elif B > 0.0:
            t_lo, t_hi = max(s_lo, -1e30), min(s_hi, -C / B)
        else:
            t_lo, t_hi = max(s_lo, -C / B), s_hi
    else:
        disc = B * B - 4.0 * A * C
        if disc < 0.0:
            if A > 0.0:
                return 1.0, -1.0
            t_lo, t_hi = s_lo, s_hi
        else:
            sq = math.sqrt(disc)
            t1 = (-B - sq) / (2.0 * A)
            t2 = (-B + sq) / (2.0 * A)
            if t1 > t2:
                t1, t2 = t2, t1
            if A > 0.0:
                t_lo, t_hi = max(s_lo, t1), min(s_hi, t2)
            else:
                a_lo, a_hi = s_lo, min(s_hi, t1)
                b_lo, b_hi = max(s_lo, t2), s_hi
                if a_hi < a_lo:
                    t_lo, t_hi = b_lo, b_hi
                elif b_hi < b_lo:
                    t_lo, t_hi = a_lo, a_hi
                else:
                    t_lo, t_hi = a_lo, b_hi
    pad = VF[v, 8]
    return max(t_lo - pad, 1e-6), min(t_hi + pad, t_max)


@njit(cache=True, inline="always")
def _dda_axis(p, d, i, cell, t_lo):
    """Grid-walk set-up along one axis: step sign, ray parameter of the first cell
    boundary, and the parameter span of one cell (1e30 when the ray is parallel)."""
    if d > 0.0:
        return 1, t_lo + ((i + 1) * cell - p) / d, cell / d
    if d < 0.0:
        return -1, t_lo + (i * cell - p) / d, -cell / d
    return 0, 1e30, 1e30


@njit(cache=True)
def _hit_volume(ox, oy, oz, dx, dy, dz, VF, VI, v, t_max, seed):
    """First foliage clump of volume v along the ray: (t, cx, cy, cz), t = -1 on a miss.

    Walks the clump cells the ray crosses (3D DDA) inside the bounding interval and
    intersects each present clump sphere analytically.
    """
    t_lo, t_hi = _interval(ox, oy, oz, dx, dy, dz, VF, VI, v, t_max)
    if t_hi <= t_lo:
        return -1.0, 0.0, 0.0, 0.0
    cell = VF[v, 8]
    # DDA in the volume's clump grid, shifted by its offset (VF[v, 10:13]) so that no
    # sensor origin sits on a grid plane (rays along a plane would pass between clumps).
    px = ox + t_lo * dx - VF[v, 10]
    py = oy + t_lo * dy - VF[v, 11]
    pz = oz + t_lo * dz - VF[v, 12]
    ix = np.int64(math.floor(px / cell))
    iy = np.int64(math.floor(py / cell))
    iz = np.int64(math.floor(pz / cell))
    sx, tmx, tdx = _dda_axis(px, dx, ix, cell, t_lo)
    sy, tmy, tdy = _dda_axis(py, dy, iy, cell, t_lo)
    sz, tmz, tdz = _dda_axis(pz, dz, iz, cell, t_lo)
    for _ in range(100000):
        present, cx, cy, cz, rb = _clump(ix, iy, iz, VF, VI, v, seed)
        if present:
            # Ray-sphere, |o + t d - c| = rb.
            qx = ox - cx
            qy = oy - cy
            qz = oz - cz
            bq = qx * dx + qy * dy + qz * dz
            cq = qx * qx + qy * qy + qz * qz - rb * rb
            disc = bq * bq - cq
            if disc >= 0.0:
                t = -bq - math.sqrt(disc)
                if t > 1e-6 and t < t_max:
                    return t, cx, cy, cz
        t_exit = min(tmx, min(tmy, tmz))
        if t_exit >= t_hi:
            break
        if tmx <= tmy and tmx <= tmz:
            ix += sx
            tmx += tdx
        elif tmy <= tmz:
            iy += sy
            tmy += tdy
        else:
            iz += sz
            tmz += tdz
    return -1.0, 0.0, 0.0, 0.0


# ----------------------------------------------------------------------------- tracing
@njit(cache=True)
def _trace(
    ox, oy, oz, dx, dy, dz, t_max, cand, n_cand, CT, CIX, CF, FR, VF, VI, TW, TP, seed, s_terr
):
    """Nearest hit: (t, kind, index, clump centre xyz, s) with kind in KIND_*; t = -1 on a miss.

    ``s_terr`` is a known lower bound of the horizontal distance of the ray's first terrain
    crossing (0 when unknown); ``s`` is such a bound found by this ray (for the next ray
    of a scanner column: in one vertical half-plane, a higher ray meets the terrain
    no closer than a lower one).
    """
    kind = KIND_NONE
    idx = -1
    cx = 0.0
    cy = 0.0
    cz = 0.0
    # The ray surely meets the terrain once it is A below the terrain plane: no object
    # beyond that point matters.
    t_best = t_max
    l1 = dz - (TP[0] * dx + TP[1] * dy)
    if l1 < 0.0:
        l0 = oz - (TP[0] * ox + TP[1] * oy - TP[2])
        t_end = (l0 + TP[4]) / (-l1) * (1.0 + 1e-9) + 1e-6
        if t_end < t_best:
            t_best = t_end
    hz = math.sqrt(dx * dx + dy * dy)
    slope = dz / hz if hz > 1e-9 else 0.0
    for m in range(n_cand):
        c = cand[m]
        near = CF[c, 2]
        if t_best * hz < near:
            break
        if hz > 1e-9:
            z1 = near * slope
            z2 = CF[c, 3] * slope
            if z1 > z2:
                z1, z2 = z2, z1
            if z2 < CF[c, 4] or z1 > CF[c, 5]:
                continue
        i = CIX[c]
        if CT[c] == 0:
            t = _hit_frustum(ox, oy, oz, dx, dy, dz, FR, i, t_best)
            if t > 0.0:
                t_best = t
                kind = KIND_FRUSTUM
                idx = i
        else:
            t, hx, hy, hz2 = _hit_volume(ox, oy, oz, dx, dy, dz, VF, VI, i, t_best, seed)
            if t > 0.0:
                t_best = t
                kind = KIND_VOLUME
                idx = i
                cx = hx
                cy = hy
                cz = hz2
    t_min = s_terr / hz if hz > 1e-9 else 0.0
    tg = _hit_terrain(ox, oy, oz, dx, dy, dz, t_best, TW, TP, t_min)
    s_new = (tg if tg > 0.0 else t_best) * hz
    if tg > 0.0:
        t_best = tg
        kind = KIND_GROUND
        idx = -1
    if kind == KIND_NONE:
        return -1.0, KIND_NONE, -1, cx, cy, cz, s_new
    return t_best, kind, idx, cx, cy, cz, s_new


@njit(cache=True)
def _raster(x, y, GR, R2, ch):
    """Bilinear lookup of channel ch of raster R2 (ny, nx, c) at scene (x, y)."""
    fx = (x - GR[0]) / GR[2] - 0.5
    fy = (y - GR[1]) / GR[2] - 0.5
    ny = R2.shape[0]
    nx = R2.shape[1]
    fx = min(max(fx, 0.0), nx - 1.001)
    fy = min(max(fy, 0.0), ny - 1.001)
    ix = int(fx)
    iy = int(fy)
    ux = fx - ix
    uy = fy - iy
    a = R2[iy, ix, ch] * (1 - ux) + R2[iy, ix + 1, ch] * ux
    b = R2[iy + 1, ix, ch] * (1 - ux) + R2[iy + 1, ix + 1, ch] * ux
    return a * (1 - uy) + b * uy


@njit(cache=True)
def _shade(
    ox, oy, oz, dx, dy, dz, t, kind, idx, cx, cy, cz, FR, FI, VF, VI, TW, TP, GC, GR, SUN, MAT,
    seed,
):  # fmt: skip
    """Colour (8-bit scale floats), NIR reflectance, class, gt_label, tree_id of a hit."""
    px = ox + t * dx
    py = oy + t * dy
    pz = oz + t * dz
    light = _raster(px, py, GR, GC, 3)
    if kind == KIND_GROUND:
        gx, gy = _terrain_grad(px, py, TW, TP)
        nn = math.sqrt(gx * gx + gy * gy + 1.0)
        nx = -gx / nn
        ny = -gy / nn
        nz = 1.0 / nn
        fine = 0.78 + 0.44 * (
            0.6 * _vnoise2(px / 0.06, py / 0.06, seed + 21)
            + 0.4 * _vnoise2(px / 0.017, py / 0.017, seed + 22)
        )
        r = _raster(px, py, GR, GC, 0) * fine
        g = _raster(px, py, GR, GC, 1) * fine
        b = _raster(px, py, GR, GC, 2) * fine
        refl = 0.3 * fine
        cls = CLASS_GROUND
        gt = 0
        tid = 0
    elif kind == KIND_FRUSTUM:
        bx = FR[idx, 0]
        by = FR[idx, 1]
        bz = FR[idx, 2]
        ax = FR[idx, 3]
        ay = FR[idx, 4]
        az = FR[idx, 5]
        L = FR[idx, 6]
        r0 = FR[idx, 7]
        k = (FR[idx, 8] - r0) / L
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
        n1 = _vnoise2(u, w, sd)
        n2 = _vnoise2(2.7 * u + 13.1, 2.7 * w, sd + 1)
        tex = 0.62 * n1 + 0.38 * n2
        m = min(max((tex - 0.32) / 0.36, 0.0), 1.0)
        m = m * m * (3.0 - 2.0 * m)
        tint = 0.88 + 0.24 * _u01(_hash4(idx, 5, 5, seed))
        r = (MAT[mat, 3] + (MAT[mat, 0] - MAT[mat, 3]) * m) * tint
        g = (MAT[mat, 4] + (MAT[mat, 1] - MAT[mat, 4]) * m) * tint
        b = (MAT[mat, 5] + (MAT[mat, 2] - MAT[mat, 5]) * m) * tint
        # Moss and lichen near the base of some stems.
        hb = pz - _terrain(px, py, TW, TP)
        if FI[idx, 2] == 1 and hb < 1.2:
            moss = _vnoise2(u * 0.5, w * 2.0 + 7.0, sd + 9)
            mw = max(0.0, moss - 0.55) * 2.0 * (1.2 - hb) / 1.2
            r = r * (1 - mw) + 80.0 * mw
            g = g * (1 - mw) + 96.0 * mw
            b = b * (1 - mw) + 50.0 * mw
        refl = MAT[mat, 8] * (0.8 + 0.4 * m)
        cls = FI[idx, 1]
        gt = FI[idx, 2]
        tid = FI[idx, 3]
    else:
        nx = px - cx
        ny = py - cy
        nz = pz - cz
        nn = math.sqrt(nx * nx + ny * ny + nz * nz) + 1e-12
        nx /= nn
        ny /= nn
        nz /= nn
        hc = _hash4(
            np.int64(math.floor(cx * 100.0)), np.int64(math.floor(cy * 100.0)), idx, seed + 55
        )
        v1 = _u01(hc)
        v2 = _u01(_mix32(hc ^ 0x1234567))
        kind_v = VI[idx, 1]
        if kind_v == VOL_CROWN:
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


@njit(cache=True)
def _candidates(az_lo, az_hi, CF, cand):
    """Fill cand with culling-table rows whose azimuth interval meets [az_lo, az_hi]."""
    n = 0
    mid = 0.5 * (az_lo + az_hi)
    half_w = 0.5 * (az_hi - az_lo)
    for c in range(CF.shape[0]):
        if CF[c, 1] >= math.pi:
            cand[n] = c
            n += 1
            continue
        d = abs(mid - CF[c, 0]) % (2.0 * math.pi)
        if d > math.pi:
            d = 2.0 * math.pi - d
        if d <= CF[c, 1] + half_w + 1e-9:
            cand[n] = c
            n += 1
    return n


@njit(parallel=True, cache=True)
def scan_columns(
    col_az,
    col_index,
    el,
    origin,
    t_max,
    noise_sd,
    CT,
    CIX,
    CF,
    FR,
    FI,
    VF,
    VI,
    TW,
    TP,
    GC,
    GR,
    SUN,
    MAT,
    seed,
    out_t,
    out_rgb,
    out_refl,
    out_cls,
    out_gt,
    out_tid,
):
    """Cast a block of scanner columns (all elevations ``el`` at each azimuth).

    ``col_az`` are scene-frame azimuths (rad), ``col_index`` their global column numbers
    (ray number = col_index * len(el) + row). Outputs are (n_cols, n_rows); ``out_t`` is
    the noisy range, -1 where nothing is hit within ``t_max``.
    """
    nc = col_az.shape[0]
    nr = el.shape[0]
    ascending = True
    for i in range(1, nr):
        if not el[i] > el[i - 1] or el[i] >= 0.5 * math.pi:
            ascending = False
    ox = origin[0]
    oy = origin[1]
    oz = origin[2]
    for j in prange(nc):
        cand = np.empty(CF.shape[0], dtype=np.int64)
        n_cand = _candidates(col_az[j], col_az[j], CF, cand)
        ca = math.cos(col_az[j])
        sa = math.sin(col_az[j])
        s_terr = 0.0
        for i in range(nr):
            ce = math.cos(el[i])
            dx = ce * ca
            dy = ce * sa
            dz = math.sin(el[i])
            ray_id = col_index[j] * nr + i
            t, kind, idx, cx, cy, cz, s_new = _trace(
                ox, oy, oz, dx, dy, dz, t_max, cand, n_cand, CT, CIX, CF, FR, VF, VI, TW, TP, seed,
                s_terr if ascending else 0.0,
            )  # fmt: skip
            s_terr = max(s_terr, 0.98 * s_new)
            if kind == KIND_NONE:
                out_t[j, i] = -1.0
                continue
            r, g, b, refl, cls, gt, tid = _shade(
                ox, oy, oz, dx, dy, dz, t, kind, idx, cx, cy, cz, FR, FI, VF, VI, TW, TP, GC, GR,
                SUN, MAT, seed,
            )  # fmt: skip
            tn = t + noise_sd * _gauss(ray_id, seed + 77)
            out_t[j, i] = tn if tn < t_max else -1.0
            out_rgb[j, i, 0] = r
            out_rgb[j, i, 1] = g
            out_rgb[j, i, 2] = b
            out_refl[j, i] = refl / (1.0 + (t / 60.0) ** 2)
            out_cls[j, i] = cls
            out_gt[j, i] = gt
            out_tid[j, i] = tid


@njit(parallel=True, cache=True)
def render_image(
    origin,
    fwd,
    right,
    up,
    tan_half_w,
    tan_half_h,
    width,
    height,
    t_max,
    CT,
    CIX,
    CF,
    FR,
    FI,
    VF,
    VI,
    TW,
    TP,
    GC,
    GR,
    SUN,
    MAT,
    seed,
    out_rgb,
    out_mask,
):
    """Render a pinhole image (height, width): RGB (8-bit scale floats) and stem mask."""
    ox = origin[0]
    oy = origin[1]
    oz = origin[2]
    for col in prange(width):
        uu = ((col + 0.5) / width * 2.0 - 1.0) * tan_half_w
        # Azimuth range of the column's rays: top, middle and bottom rows.
        az_lo = 1e30
        az_hi = -1e30
        az_ref = math.atan2(fwd[1] + uu * right[1], fwd[0] + uu * right[0])
        for vv in (-tan_half_h, 0.0, tan_half_h):
            x = fwd[0] + uu * right[0] + vv * up[0]
            y = fwd[1] + uu * right[1] + vv * up[1]
            a = math.atan2(y, x)
            d = a - az_ref
            if d > math.pi:
                a -= 2 * math.pi
            elif d < -math.pi:
                a += 2 * math.pi
            az_lo = min(az_lo, a)
            az_hi = max(az_hi, a)
        cand = np.empty(CF.shape[0], dtype=np.int64)
        n_cand = _candidates(az_lo - 0.01, az_hi + 0.01, CF, cand)
        for row in range(height):
            vv = (1.0 - (row + 0.5) / height * 2.0) * tan_half_h
            dx = fwd[0] + uu * right[0] + vv * up[0]
            dy = fwd[1] + uu * right[1] + vv * up[1]
            dz = fwd[2] + uu * right[2] + vv * up[2]
            dn = math.sqrt(dx * dx + dy * dy + dz * dz)
            dx /= dn
            dy /= dn
            dz /= dn
            t, kind, idx, cx, cy, cz, _s = _trace(
                ox, oy, oz, dx, dy, dz, t_max, cand, n_cand, CT, CIX, CF, FR, VF, VI, TW, TP, seed,
                0.0,
            )  # fmt: skip
            if kind == KIND_NONE:
                # Sky: bright gradient, brighter towards the horizon and the sun.
                e = max(dz, 0.0)
                sun = max(dx * SUN[0] + dy * SUN[1] + dz * SUN[2], 0.0) ** 16
                out_rgb[row, col, 0] = 225.0 - 95.0 * e + 30.0 * sun
                out_rgb[row, col, 1] = 232.0 - 65.0 * e + 23.0 * sun
                out_rgb[row, col, 2] = 240.0 - 25.0 * e + 15.0 * sun
                out_mask[row, col] = 0
                continue
            r, g, b, _refl, _cls, gt, _tid = _shade(
                ox, oy, oz, dx, dy, dz, t, kind, idx, cx, cy, cz, FR, FI, VF, VI, TW, TP, GC, GR,
                SUN, MAT, seed,
            )  # fmt: skip
            # Light aerial perspective towards the sky colour.
            fog = 1.0 - math.exp(-t / 140.0)
            out_rgb[row, col, 0] = r * (1 - fog) + 200.0 * fog
            out_rgb[row, col, 1] = g * (1 - fog) + 212.0 * fog
            out_rgb[row, col, 2] = b * (1 - fog) + 225.0 * fog
            out_mask[row, col] = 255 if gt == 1 else 0


# ----------------------------------------------------------------------------- packing
@njit(cache=True)
def _fbm2(x, y, seed):
    return 0.65 * _vnoise2(x, y, seed) + 0.35 * _vnoise2(2.03 * x + 5.3, 2.03 * y + 1.7, seed + 1)


@njit(parallel=True, cache=True)
def _ground_raster(x0, cell, txy, cr, shadow_xy, ux, uy, stretch, seed, out):
    """Fill out (n, n, 4): ground colour r, g, b (8-bit scale) and light in [0.15, 1]."""
    n = out.shape[0]
    needles = np.zeros((n, n))
    occl = np.zeros((n, n))
    for t in range(txy.shape[0]):
        r = cr[t]
        for which in range(2):
            if which == 0:
                cx = txy[t, 0]
                cy = txy[t, 1]
                half = 2.5 * r
            else:
                cx = shadow_xy[t, 0]
                cy = shadow_xy[t, 1]
                half = 3.0 * r * stretch
            i0 = max(int((cy - half - x0) / cell), 0)
            i1 = min(int((cy + half - x0) / cell) + 1, n)
            j0 = max(int((cx - half - x0) / cell), 0)
            j1 = min(int((cx + half - x0) / cell) + 1, n)
            for i in range(i0, i1):
                y = x0 + (i + 0.5) * cell
                for j in range(j0, j1):
                    x = x0 + (j + 0.5) * cell
                    dx = x - cx
                    dy = y - cy
                    if which == 0:
                        needles[i, j] += math.exp(-(dx * dx + dy * dy) / (2 * (0.8 * r) ** 2))
                    else:
                        al = dx * ux + dy * uy
                        ac = -dx * uy + dy * ux
                        occl[i, j] += math.exp(
                            -(al * al) / (2 * (r * stretch) ** 2) - ac * ac / (2 * r * r)
                        )
    for i in prange(n):
        y = x0 + (i + 0.5) * cell
        for j in range(n):
            x = x0 + (j + 0.5) * cell
            litter = _fbm2(x / 2.5, y / 2.5, seed + 31)
            moss = _fbm2(x / 4.0, y / 4.0, seed + 32)
            mid = _fbm2(x / 0.6, y / 0.6, seed + 33)
            fleck = _fbm2(x / 0.5, y / 0.5, seed + 34)
            light = math.exp(-0.6 * occl[i, j]) * (0.7 + 0.3 * fleck)
            light = min(max(light, 0.15), 1.0)
            wl = min(max((litter - 0.42) / 0.16, 0.0), 1.0)
            wn = min(needles[i, j], 1.0) * 0.8
            wm = min(max((moss - 0.6) / 0.1, 0.0), 1.0) * 0.8
            f = (0.85 + 0.3 * mid) * (0.7 + 0.3 * light)
            # soil, leaf litter, needle litter, moss
            r = 96.0 * (1 - wl) + 134.0 * wl
            g = 76.0 * (1 - wl) + 98.0 * wl
            b = 62.0 * (1 - wl) + 74.0 * wl
            r = r * (1 - wn) + 130.0 * wn
            g = g * (1 - wn) + 88.0 * wn
            b = b * (1 - wn) + 64.0 * wn
            r = r * (1 - wm) + 86.0 * wm
            g = g * (1 - wm) + 100.0 * wm
            b = b * (1 - wm) + 52.0 * wm
            out[i, j, 0] = r * f
            out[i, j, 1] = g * f
            out[i, j, 2] = b * f
            out[i, j, 3] = light


def pack_scene(scene: Scene) -> dict[str, np.ndarray]:
    """Flatten ``scene`` into the arrays the kernels take.

    Returns a dict with ``FR, FI`` (frusta), ``VF, VI`` (volumes), ``TW, TP`` (terrain),
    ``GC`` (ground colour raster, channels r, g, b, light), ``GR`` (raster origin x0, y0,
    cell), ``SUN``, ``MAT`` and ``BOUND`` (per object: type, index, cx, cy, radius,
    zmin, zmax), ``seed``.

    Notes
    -----
    Memory: the ground raster is (2 (R + 12) / 0.25)^2 x 4 float32 (about 2.8 MB for R = 40 m).
    """
    seed = int(scene.seed)
    T = scene.n_trees
    axis = scene.tree_axis()
    base = np.column_stack([scene.tree_xy, scene.tree_base_z]).reshape(-1, 3)
    r0 = scene.tree_r0() if T else np.zeros(0)
    fr = [np.column_stack([base, axis, scene.tree_height_m, r0, np.zeros(T)])]
    fi = [
        np.column_stack(
            [
                scene.tree_species.astype(np.int64),
                np.full(T, CLASS_HIGH_VEG),
                np.ones(T, dtype=np.int64),
                np.arange(1, T + 1),
            ]
        )
    ]
    P = scene.pole_xy.shape[0]
    fr.append(
        np.column_stack(
            [
                scene.pole_xy,
                scene.pole_base_z,
                np.tile([0.0, 0.0, 1.0], (P, 1)),
                scene.pole_height_m + 0.5,
                scene.pole_radius_m,
                scene.pole_radius_m,
            ]
        ).reshape(-1, 9)
    )
    fi.append(
        np.column_stack(
            [scene.pole_material.astype(np.int64), np.full(P, CLASS_POLE), np.zeros(P), np.zeros(P)]
        ).reshape(-1, 4)
    )
    nl = scene.log_xyz.shape[0]
    la = np.radians(scene.log_azimuth_deg)
    half = 0.5 * scene.log_length_m
    p0 = scene.log_xyz[:, :2] - half[:, None] * np.column_stack([np.cos(la), np.sin(la)])
    p1 = scene.log_xyz[:, :2] + half[:, None] * np.column_stack([np.cos(la), np.sin(la)])
    z0 = terrain_height(scene, p0[:, 0], p0[:, 1]) + 0.6 * scene.log_radius_m
    z1 = terrain_height(scene, p1[:, 0], p1[:, 1]) + 0.6 * scene.log_radius_m
    v = np.column_stack([p1 - p0, z1 - z0]).reshape(-1, 3)
    vl = np.linalg.norm(v, axis=1) if nl else np.zeros(0)
    fr.append(
        np.column_stack(
            [
                p0,
                z0,
                v / np.maximum(vl, 1e-9)[:, None],
                vl,
                scene.log_radius_m,
                0.85 * scene.log_radius_m,
            ]
        ).reshape(-1, 9)
    )
    fi.append(
        np.column_stack(
            [np.full(nl, MAT_LOG), np.full(nl, CLASS_LOW_VEG), np.zeros(nl), np.zeros(nl)]
        ).reshape(-1, 4)
    )
    FR = np.ascontiguousarray(np.vstack(fr), dtype=np.float64)
    FI = np.ascontiguousarray(np.vstack(fi), dtype=np.int64)

    # Porous volumes: crowns then shrubs.
    cb = base + axis * scene.tree_crown_base_m[:, None]
    clen = scene.tree_height_m - scene.tree_crown_base_m + 0.4
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xC0105]))
    dens_c = rng.uniform(0.75, 0.95, T)
    vf = [
        np.column_stack(
            [
                cb,
                axis,
                clen,
                scene.tree_crown_radius_m,
                np.full(T, 0.32),
                dens_c,
                rng.random((T, 3)) * 0.32,
            ]
        ).reshape(-1, 13)
    ]
    vi = [
        np.column_stack(
            [
                np.full(T, SHAPE_CONE),
                np.full(T, VOL_CROWN),
                np.full(T, CLASS_HIGH_VEG),
                np.arange(1, T + 1),
                scene.tree_species.astype(np.int64),
            ]
        ).reshape(-1, 5)
    ]
    S = scene.shrub_xyz.shape[0]
    vf.append(
        np.column_stack(
            [
                scene.shrub_xyz,
                np.tile([0.0, 0.0, 1.0], (S, 1)),
                scene.shrub_height_m,
                scene.shrub_radius_m,
                np.full(S, 0.14),
                rng.uniform(0.6, 0.85, S),
                rng.random((S, 3)) * 0.14,
            ]
        ).reshape(-1, 13)
    )
    vi.append(
        np.column_stack(
            [
                np.full(S, SHAPE_ELLIPSOID),
                np.full(S, VOL_SHRUB),
                np.full(S, CLASS_LOW_VEG),
                np.zeros(S),
                np.zeros(S),
            ]
        ).reshape(-1, 5)
    )
    VF = np.ascontiguousarray(np.vstack(vf), dtype=np.float64)
    VI = np.ascontiguousarray(np.vstack(vi), dtype=np.int64)

    # Terrain.
    TW = np.ascontiguousarray(scene.terrain_waves, dtype=np.float64)
    gx, gy = scene.terrain_plane
    G = float(np.sum(np.abs(TW[:, 0]) * np.hypot(TW[:, 1], TW[:, 2])))
    TP = np.array([gx, gy, scene.terrain_z0, G * 1.02 + 1e-6, float(np.sum(np.abs(TW[:, 0])))])

    # Ground raster: soil / litter / needle litter / moss, and the light (shadow) map.
    cell = 0.25
    ext = scene.outer_radius_m + 12.0
    n = int(math.ceil(2 * ext / cell))
    x0 = -ext
    sun = scene.sun_direction
    sun_h = sun[:2] / max(sun[2], 0.2)
    shadow_xy = np.zeros((T, 2))
    if T:
        ground_c = terrain_height(scene, scene.tree_xy[:, 0], scene.tree_xy[:, 1])
        cbase = scene.tree_crown_base_m
        mid_s = cbase + 0.35 * (scene.tree_height_m - cbase)
        top = base + axis * mid_s[:, None]
        h = top[:, 2] - ground_c
        shadow_xy = top[:, :2] - sun_h[None, :] * h[:, None]
    u = sun_h / max(float(np.hypot(*sun_h)), 1e-9)
    GC = np.zeros((n, n, 4), dtype=np.float32)
    _ground_raster(
        x0, cell, np.ascontiguousarray(scene.tree_xy, dtype=np.float64).reshape(-1, 2),
        np.ascontiguousarray(scene.tree_crown_radius_m, dtype=np.float64),
        np.ascontiguousarray(shadow_xy), float(u[0]), float(u[1]),
        1.0 / max(float(sun[2]), 0.3), np.int64(seed & M32), GC,
    )  # fmt: skip
    GR = np.array([x0, x0, cell, 0.0])

    # Bounding circles (scene frame) for culling.
    def bounds(b, a, L, R):
        e = b + a * L[:, None]
        c = 0.5 * (b[:, :2] + e[:, :2])
        rad = 0.5 * np.hypot(e[:, 0] - b[:, 0], e[:, 1] - b[:, 1]) + R
        zmin = np.minimum(b[:, 2], e[:, 2]) - R
        zmax = np.maximum(b[:, 2], e[:, 2]) + R
        return np.column_stack([c, rad, zmin, zmax])

    bf = bounds(FR[:, :3], FR[:, 3:6], FR[:, 6], np.maximum(FR[:, 7], FR[:, 8]))
    bv = bounds(VF[:, :3], VF[:, 3:6], VF[:, 6], VF[:, 7])
    BOUND = np.vstack(
        [
            np.column_stack([np.zeros(len(FR)), np.arange(len(FR)), bf]),
            np.column_stack([np.ones(len(VF)), np.arange(len(VF)), bv]),
        ]
    )
    return {
        "FR": FR,
        "FI": FI,
        "VF": VF,
        "VI": VI,
        "TW": TW,
        "TP": TP,
        "GC": GC,
        "GR": GR,
        "SUN": np.ascontiguousarray(sun, dtype=np.float64),
        "MAT": MATERIALS,
        "BOUND": BOUND,
        "seed": np.int64(seed & M32),
    }


def cull_table(packed: dict[str, np.ndarray], origin: np.ndarray):
    """Culling table seen from ``origin`` (scene frame), sorted by horizontal near distance.

    Returns ``(CT, CIX, CF)``: object type (0 frustum, 1 volume), index into its arrays,
    and float rows ``az_centre, az_half_width, near, far, zmin - oz, zmax - oz``
    (``az_half_width = pi`` when the bounding circle contains the origin).
    """
    B = packed["BOUND"]
    dx = B[:, 2] - origin[0]
    dy = B[:, 3] - origin[1]
    r = B[:, 4]
    d = np.hypot(dx, dy)
    inside = d <= r + 1e-6
    half = np.where(inside, np.pi, np.arcsin(np.clip(r / np.maximum(d, 1e-12), 0, 1)))
    near = np.maximum(d - r, 0.0)
    CF = np.column_stack(
        [np.arctan2(dy, dx), half, near, d + r, B[:, 5] - origin[2], B[:, 6] - origin[2]]
    )
    order = np.argsort(near, kind="stable")
    return (
        np.ascontiguousarray(B[order, 0].astype(np.int64)),
        np.ascontiguousarray(B[order, 1].astype(np.int64)),
        np.ascontiguousarray(CF[order]),
    )
