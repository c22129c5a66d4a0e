"""Ray-surface intersections of the procedural forest scenes (numba).

* the terrain height field (plane + cosine waves), hit by Lipschitz sphere tracing and
  Newton refinement (:func:`hit_terrain`);
* solid *frusta* (tapered cylinders: stems, poles and fallen logs), hit analytically
  (:func:`hit_frustum`);
* porous *volumes* (conifer crowns and shrubs), walked cell by cell through a hashed
  pattern of foliage clumps (:func:`hit_volume`), so that stems behind crowns are partly
  visible through gaps.

The arrays are those of :class:`cubeseg.synthetic.packing.PackedScene`: ``TW, TP``
(terrain), ``FR`` (frusta), ``VF, VI`` (volumes).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from cubeseg.synthetic.noise import hash4, mix32, u01
from cubeseg.synthetic.scene import SHAPE_CONE, VOL_CROWN

__all__ = [
    "KIND_FRUSTUM",
    "KIND_GROUND",
    "KIND_NONE",
    "KIND_VOLUME",
    "frustum_row",
    "hit_frustum",
    "hit_terrain",
    "hit_volume",
    "terrain_grad",
    "terrain_z",
]

#: What a ray hit: nothing, the terrain, a frustum or a foliage clump of a volume.
KIND_NONE, KIND_GROUND, KIND_FRUSTUM, KIND_VOLUME = 0, 1, 2, 3


# ----------------------------------------------------------------------------- terrain
@njit(cache=True)
def terrain_z(x, y, TW, TP):
    """Terrain height at (x, y)."""
    z = TP[0] * x + TP[1] * y - TP[2]
    for k in range(TW.shape[0]):
        z += TW[k, 0] * math.cos(TW[k, 1] * x + TW[k, 2] * y + TW[k, 3])
    return z


@njit(cache=True)
def terrain_grad(x, y, TW, TP):
    """Terrain gradient (dz/dx, dz/dy) at (x, y)."""
    gx = TP[0]
    gy = TP[1]
    for k in range(TW.shape[0]):
        s = -TW[k, 0] * math.sin(TW[k, 1] * x + TW[k, 2] * y + TW[k, 3])
        gx += s * TW[k, 1]
        gy += s * TW[k, 2]
    return gx, gy


@njit(cache=True)
def _bisect_terrain(ox, oy, oz, dx, dy, dz, TW, TP, lo, hi):
    """The crossing inside [lo, hi] (above the terrain at lo, not at hi), by bisection."""
    for _k in range(30):
        mid = 0.5 * (lo + hi)
        if oz + mid * dz - terrain_z(ox + mid * dx, oy + mid * dy, TW, TP) > 0.0:
            lo = mid
        else:
            hi = mid
    return hi


@njit(cache=True)
def _newton_terrain(ox, oy, oz, dx, dy, dz, TW, TP, t, r):
    """Newton on f(t) = z(t) - h(x(t), y(t)) from the safe point t: (accepted, root).

    The root is accepted when Newton converged forward within ``3 r + 0.25`` of t and the
    ray stays above the terrain at three points before it.
    """
    tn = t
    ok = False
    for _k in range(10):
        px = ox + tn * dx
        py = oy + tn * dy
        fn = oz + tn * dz - terrain_z(px, py, TW, TP)
        gx, gy = terrain_grad(px, py, TW, TP)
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
    if not (ok and tn - t <= 3.0 * r + 0.25):
        return False, tn
    for q in range(1, 4):
        tq = t + (tn - t) * q / 4.0
        if oz + tq * dz - terrain_z(ox + tq * dx, oy + tq * dy, TW, TP) <= 0.0:
            return False, tn
    return True, tn


@njit(cache=True)
def hit_terrain(ox, oy, oz, dx, dy, dz, t_max, TW, TP, t_min):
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
        f = oz + t * dz - terrain_z(px, py, TW, TP)
        r = f / rate
        if omega > 1.0 and step_len > 0.0 and (f <= 0.0 or r + r_prev < step_len):
            # The relaxed step may have skipped a crossing: redo it as a safe step.
            omega = 1.0
            t = t_prev + r_prev
            step_len = 0.0
            continue
        if f <= 0.0:
            # Stepped just through the surface (minimum step): bisect [t_prev, t].
            hi = _bisect_terrain(ox, oy, oz, dx, dy, dz, TW, TP, t_prev, t)
            return hi if hi < t_max else -1.0
        if f < f_try:
            ok, tn = _newton_terrain(ox, oy, oz, dx, dy, dz, TW, TP, t, r)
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
@njit(cache=True, inline="always")
def frustum_row(FR, i):
    """Frustum i: base x, y, z, unit axis x, y, z, length, base radius, top radius."""
    return FR[i, 0], FR[i, 1], FR[i, 2], FR[i, 3], FR[i, 4], FR[i, 5], FR[i, 6], FR[i, 7], FR[i, 8]


@njit(cache=True)
def hit_frustum(ox, oy, oz, dx, dy, dz, FR, i, t_max):
    """Nearest t in (1e-6, t_max) where the ray meets the side of frustum i, or -1."""
    bx, by, bz, ax, ay, az, L, r0, r1 = frustum_row(FR, i)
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
    h = hash4(ix, iy, iz, seed + v * 7919)
    if u01(h) >= p_occ:
        return False, 0.0, 0.0, 0.0, 0.0
    h2 = mix32(h ^ 0x51ED27)
    h3 = mix32(h2 ^ 0x3C6EF3)
    h4 = mix32(h3 ^ 0x2545F4)
    h5 = mix32(h4 ^ 0x7A3B11)
    rbf = 0.3 + 0.18 * u01(h4)
    off = 0.49 - rbf
    cx = (ix + 0.5 + off * (2.0 * u01(h2) - 1.0)) * cell + gx
    cy = (iy + 0.5 + off * (2.0 * u01(h3) - 1.0)) * cell + gy
    cz = (iz + 0.5 + off * (2.0 * u01(h5) - 1.0)) * cell + gz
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
def hit_volume(ox, oy, oz, dx, dy, dz, VF, VI, v, t_max, seed):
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
