"""Numba ray-casting kernels for the procedural forest scenes.

Two kernels cast rays through a :class:`~cubeseg.synthetic.packing.PackedScene` seen
from one origin (its :class:`~cubeseg.synthetic.packing.CullTable`), ``prange`` over
columns:

* :func:`scan_columns`: a block of scanner columns (every elevation at each azimuth),
  with range noise; along a column a higher ray cannot meet the terrain closer
  (horizontally) than a lower one, so each ray starts its terrain search where the
  previous one found the terrain;
* :func:`render_image`: a pinhole image with a sky and aerial perspective, and its stem
  mask.

Per ray, :func:`trace` finds the nearest hit among the column's candidate objects
(:mod:`cubeseg.synthetic.surfaces`) and the terrain, and
:func:`cubeseg.synthetic.shading.shade` colours it. Inputs and outputs are small frozen
dataclasses; numba takes plain arrays, so the kernels get their fields as tuples
(``.arrays()``, in field order).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numba
import numpy as np
from numba import njit, prange

from cubeseg.synthetic.noise import gauss
from cubeseg.synthetic.packing import CullTable, PackedScene
from cubeseg.synthetic.shading import shade
from cubeseg.synthetic.surfaces import (
    KIND_FRUSTUM,
    KIND_GROUND,
    KIND_NONE,
    KIND_VOLUME,
    hit_frustum,
    hit_terrain,
    hit_volume,
)

__all__ = [
    "ColumnHits",
    "ColumnRays",
    "ImageRays",
    "candidates",
    "numba_threads",
    "render_image",
    "scan_columns",
    "trace",
]


@dataclass(frozen=True, eq=False)
class ColumnRays:
    """A block of scanner columns: every elevation ``el`` (rad, ascending) at each azimuth.

    ``az``: scene-frame column azimuths (rad); ``index``: their global column numbers
    (ray number = index * len(el) + row, the seed of its range noise); ``origin``: the
    scanner centre (scene frame); ``t_max``: largest range; ``noise_sd``: range noise (m).
    """

    az: np.ndarray
    index: np.ndarray
    el: np.ndarray
    origin: np.ndarray
    t_max: float
    noise_sd: float

    def arrays(self) -> tuple:
        """``(az, index, el, origin, t_max, noise_sd)`` for the kernel."""
        return (self.az, self.index, self.el, self.origin, self.t_max, self.noise_sd)


@dataclass(frozen=True, eq=False)
class ColumnHits:
    """What the rays of a block of columns hit, ``(n_cols, n_rows)`` each.

    ``t``: noisy range, -1 where nothing is hit within ``t_max``; ``rgb``: colour (8-bit
    scale floats, ``(n_cols, n_rows, 3)``); ``refl``: NIR return; ``cls``: ASPRS class;
    ``gt``: gt_label; ``tid``: tree_id.
    """

    t: np.ndarray
    rgb: np.ndarray
    refl: np.ndarray
    cls: np.ndarray
    gt: np.ndarray
    tid: np.ndarray

    @classmethod
    def empty(cls, n_cols: int, n_rows: int) -> ColumnHits:
        """Output arrays for ``n_cols`` columns of ``n_rows`` rays."""
        return cls(
            t=np.empty((n_cols, n_rows)),
            rgb=np.zeros((n_cols, n_rows, 3), dtype=np.float32),
            refl=np.zeros((n_cols, n_rows), dtype=np.float32),
            cls=np.zeros((n_cols, n_rows), dtype=np.uint8),
            gt=np.zeros((n_cols, n_rows), dtype=np.uint8),
            tid=np.zeros((n_cols, n_rows), dtype=np.int32),
        )

    def arrays(self) -> tuple:
        """``(t, rgb, refl, cls, gt, tid)`` for the kernel."""
        return (self.t, self.rgb, self.refl, self.cls, self.gt, self.tid)


@dataclass(frozen=True, eq=False)
class ImageRays:
    """The rays of a pinhole image (scene frame): centre ``origin``, unit axes ``fwd,
    right, up``, half extents ``tan_w, tan_h`` of the image plane, ``width x height``
    pixels, largest range ``t_max``."""

    origin: np.ndarray
    fwd: np.ndarray
    right: np.ndarray
    up: np.ndarray
    tan_w: float
    tan_h: float
    width: int
    height: int
    t_max: float

    def arrays(self) -> tuple:
        """``(origin, fwd, right, up, tan_w, tan_h, width, height, t_max)`` for the kernel."""
        return (self.origin, self.fwd, self.right, self.up, self.tan_w, self.tan_h,
                self.width, self.height, self.t_max)  # fmt: skip


@njit(cache=True)
def trace(ox, oy, oz, dx, dy, dz, t_max, cand, n_cand, cull, scene, s_terr):
    """Nearest hit: (t, kind, index, clump centre xyz, s) with kind in KIND_*; t = -1 on a miss.

    ``cand[:n_cand]`` are the rows of the culling table ``cull`` to test, ``scene`` is
    :meth:`PackedScene.arrays`. ``s_terr`` is a known lower bound of the horizontal
    distance of the ray's first terrain crossing (0 when unknown); ``s`` is such a bound
    found by this ray (for the next ray of a scanner column: in one vertical half-plane,
    a higher ray meets the terrain no closer than a lower one).
    """
    CT, CIX, CF = cull
    FR, _FI, VF, VI, TW, TP, _GC, _GR, _SUN, _MAT, seed = scene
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
            t = hit_frustum(ox, oy, oz, dx, dy, dz, FR, i, t_best)
            if t > 0.0:
                t_best = t
                kind = KIND_FRUSTUM
                idx = i
        else:
            t, hx, hy, hz2 = hit_volume(ox, oy, oz, dx, dy, dz, VF, VI, i, t_best, seed)
            if t > 0.0:
                t_best = t
                kind = KIND_VOLUME
                idx = i
                cx = hx
                cy = hy
                cz = hz2
    t_min = s_terr / hz if hz > 1e-9 else 0.0
    tg = hit_terrain(ox, oy, oz, dx, dy, dz, t_best, TW, TP, t_min)
    s_new = (tg if tg > 0.0 else t_best) * hz
    if tg > 0.0:
        t_best = tg
        kind = KIND_GROUND
        idx = -1
    if kind == KIND_NONE:
        return -1.0, KIND_NONE, -1, cx, cy, cz, s_new
    return t_best, kind, idx, cx, cy, cz, s_new


@njit(cache=True)
def candidates(az_lo, az_hi, CF, cand):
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
def _scan_kernel(rays, cull, scene, out):
    col_az, col_index, el, origin, t_max, noise_sd = rays
    out_t, out_rgb, out_refl, out_cls, out_gt, out_tid = out
    CF = cull[2]
    seed = scene[10]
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
        n_cand = candidates(col_az[j], col_az[j], CF, cand)
        ca = math.cos(col_az[j])
        sa = math.sin(col_az[j])
        s_terr = 0.0
        for i in range(nr):
            ce = math.cos(el[i])
            dx = ce * ca
            dy = ce * sa
            dz = math.sin(el[i])
            ray_id = col_index[j] * nr + i
            t, kind, idx, cx, cy, cz, s_new = trace(
                ox, oy, oz, dx, dy, dz, t_max, cand, n_cand, cull, scene,
                s_terr if ascending else 0.0,
            )  # fmt: skip
            s_terr = max(s_terr, 0.98 * s_new)
            if kind == KIND_NONE:
                out_t[j, i] = -1.0
                continue
            r, g, b, refl, cls, gt, tid = shade(
                ox, oy, oz, dx, dy, dz, t, kind, idx, cx, cy, cz, scene
            )
            tn = t + noise_sd * gauss(ray_id, seed + 77)
            out_t[j, i] = tn if tn < t_max else -1.0
            out_rgb[j, i, 0] = r
            out_rgb[j, i, 1] = g
            out_rgb[j, i, 2] = b
            out_refl[j, i] = refl / (1.0 + (t / 60.0) ** 2)
            out_cls[j, i] = cls
            out_gt[j, i] = gt
            out_tid[j, i] = tid


def scan_columns(rays: ColumnRays, scene: PackedScene, cull: CullTable) -> ColumnHits:
    """Cast a block of scanner columns; ``cull`` is the culling table from ``rays.origin``."""
    hits = ColumnHits.empty(rays.az.shape[0], rays.el.shape[0])
    _scan_kernel(rays.arrays(), cull.arrays(), scene.arrays(), hits.arrays())
    return hits


@njit(cache=True)
def _column_azimuths(fwd, right, up, uu, tan_half_h):
    """Azimuth range (rad) of an image column's rays: top, middle and bottom rows."""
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
    return az_lo, az_hi


@njit(parallel=True, cache=True)
def _image_kernel(view, cull, scene, out_rgb, out_mask):
    origin, fwd, right, up, tan_half_w, tan_half_h, width, height, t_max = view
    CF = cull[2]
    SUN = scene[8]
    ox = origin[0]
    oy = origin[1]
    oz = origin[2]
    for col in prange(width):
        uu = ((col + 0.5) / width * 2.0 - 1.0) * tan_half_w
        az_lo, az_hi = _column_azimuths(fwd, right, up, uu, tan_half_h)
        cand = np.empty(CF.shape[0], dtype=np.int64)
        n_cand = candidates(az_lo - 0.01, az_hi + 0.01, CF, cand)
        for row in range(height):
            vv = (1.0 - (row + 0.5) / height * 2.0) * tan_half_h
            dx = fwd[0] + uu * right[0] + vv * up[0]
            dy = fwd[1] + uu * right[1] + vv * up[1]
            dz = fwd[2] + uu * right[2] + vv * up[2]
            dn = math.sqrt(dx * dx + dy * dy + dz * dz)
            dx /= dn
            dy /= dn
            dz /= dn
            t, kind, idx, cx, cy, cz, _s = trace(
                ox, oy, oz, dx, dy, dz, t_max, cand, n_cand, cull, scene, 0.0
            )
            if kind == KIND_NONE:
                # Sky: bright gradient, brighter towards the horizon and the sun.
                e = max(dz, 0.0)
                sun = max(dx * SUN[0] + dy * SUN[1] + dz * SUN[2], 0.0) ** 16
                out_rgb[row, col, 0] = 225.0 - 95.0 * e + 30.0 * sun
                out_rgb[row, col, 1] = 232.0 - 65.0 * e + 23.0 * sun
                out_rgb[row, col, 2] = 240.0 - 25.0 * e + 15.0 * sun
                out_mask[row, col] = 0
                continue
            r, g, b, _refl, _cls, gt, _tid = shade(
                ox, oy, oz, dx, dy, dz, t, kind, idx, cx, cy, cz, scene
            )
            # Light aerial perspective towards the sky colour.
            fog = 1.0 - math.exp(-t / 140.0)
            out_rgb[row, col, 0] = r * (1 - fog) + 200.0 * fog
            out_rgb[row, col, 1] = g * (1 - fog) + 212.0 * fog
            out_rgb[row, col, 2] = b * (1 - fog) + 225.0 * fog
            out_mask[row, col] = 255 if gt == 1 else 0


def render_image(
    view: ImageRays, scene: PackedScene, cull: CullTable
) -> tuple[np.ndarray, np.ndarray]:
    """Render a pinhole image: ``(height, width, 3)`` float32 RGB (8-bit scale) and the
    ``(height, width)`` uint8 stem mask (255 stem); ``cull`` is seen from ``view.origin``."""
    rgb = np.zeros((view.height, view.width, 3), dtype=np.float32)
    mask = np.zeros((view.height, view.width), dtype=np.uint8)
    _image_kernel(view.arrays(), cull.arrays(), scene.arrays(), rgb, mask)
    return rgb, mask


@contextmanager
def numba_threads(threads: int) -> Iterator[None]:
    """Run the kernels on ``threads`` numba threads inside the block (results do not
    depend on it), then restore the previous number."""
    old = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(old)
