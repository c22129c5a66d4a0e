"""The scene as the flat arrays the ray-casting kernels take, and its culling table.

:func:`pack_scene` flattens a :class:`~cubeseg.synthetic.scene.Scene` into a
:class:`PackedScene`: solid frusta (stems, poles, fallen logs), porous volumes (crowns,
shrubs), the terrain, the ground colour and light raster, the sun and the bark
materials, plus a bounding circle and z range per object.

:func:`cull_table` turns the bounds into azimuth intervals, horizontal near/far
distances and relative z ranges seen from one sensor origin, sorted by near distance (a
:class:`CullTable`). A kernel keeps, per azimuth column (scanner) or image column
(camera), only the objects whose azimuth interval covers the column, and per ray skips
objects whose z range the ray misses and stops as soon as the nearest hit is closer than
the next object's near distance.

numba takes plain arrays: the kernels get :meth:`PackedScene.arrays` and
:meth:`CullTable.arrays` (tuples of the fields, in field order), not the dataclasses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit, prange

from cubeseg.synthetic.noise import M32, fbm2
from cubeseg.synthetic.scene import (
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
from cubeseg.synthetic.shading import MATERIALS

__all__ = ["CullTable", "PackedScene", "cull_table", "pack_scene"]


@dataclass(frozen=True, eq=False)
class PackedScene:
    """A scene as flat arrays (scene frame, metres).

    Attributes
    ----------
    FR, FI
        Frusta (stems, then poles, then logs): float rows ``base x, y, z, unit axis x, y, z,
        length, radius at the base, radius at the top``; int rows ``material, class,
        gt_label, tree_id``.
    VF, VI
        Porous volumes (crowns, then shrubs): float rows ``base x, y, z, unit axis x, y, z,
        length, radius, clump cell, density, grid offset x, y, z``; int rows ``shape,
        kind, class, tree_id, species``.
    TW, TP
        Terrain waves ``(K, 4)`` and ``gx, gy, z0, Lipschitz bound, amplitude bound``.
    GC, GR
        Ground raster ``(n, n, 4)`` float32 (r, g, b on the 8-bit scale, light) and its
        origin x0, y0 and cell size.
    SUN, MAT
        Unit vector towards the sun; the bark material table.
    seed
        The scene seed as the kernels' hash seed (int64, 32 bits).
    BOUND
        Per object: type (0 frustum, 1 volume), index, cx, cy, radius, zmin, zmax (for
        :func:`cull_table`; not a kernel argument).
    """

    FR: np.ndarray
    FI: np.ndarray
    VF: np.ndarray
    VI: np.ndarray
    TW: np.ndarray
    TP: np.ndarray
    GC: np.ndarray
    GR: np.ndarray
    SUN: np.ndarray
    MAT: np.ndarray
    seed: np.int64
    BOUND: np.ndarray

    def arrays(self) -> tuple:
        """``(FR, FI, VF, VI, TW, TP, GC, GR, SUN, MAT, seed)``: the kernels' scene."""
        return (self.FR, self.FI, self.VF, self.VI, self.TW, self.TP, self.GC, self.GR,
                self.SUN, self.MAT, self.seed)  # fmt: skip


@dataclass(frozen=True, eq=False)
class CullTable:
    """The scene's objects seen from one origin, sorted by horizontal near distance.

    ``CT``: object type (0 frustum, 1 volume); ``CIX``: index into its arrays; ``CF``:
    float rows ``az_centre, az_half_width, near, far, zmin - oz, zmax - oz``
    (``az_half_width = pi`` when the bounding circle contains the origin).
    """

    CT: np.ndarray
    CIX: np.ndarray
    CF: np.ndarray

    def arrays(self) -> tuple:
        """``(CT, CIX, CF)``: the kernels' culling table."""
        return (self.CT, self.CIX, self.CF)

    def select(self, keep: np.ndarray) -> CullTable:
        """The rows where ``keep`` is true (order kept)."""
        return CullTable(*(np.ascontiguousarray(a[keep]) for a in self.arrays()))


def _stem_frusta(scene: Scene, base: np.ndarray, axis: np.ndarray):
    T = scene.n_trees
    r0 = scene.tree_r0() if T else np.zeros(0)
    fr = np.column_stack([base, axis, scene.tree_height_m, r0, np.zeros(T)])
    fi = np.column_stack(
        [
            scene.tree_species.astype(np.int64),
            np.full(T, CLASS_HIGH_VEG),
            np.ones(T, dtype=np.int64),
            np.arange(1, T + 1),
        ]
    )
    return fr, fi


def _pole_frusta(scene: Scene):
    P = scene.pole_xy.shape[0]
    fr = np.column_stack(
        [
            scene.pole_xy,
            scene.pole_base_z,
            np.tile([0.0, 0.0, 1.0], (P, 1)),
            scene.pole_height_m + 0.5,
            scene.pole_radius_m,
            scene.pole_radius_m,
        ]
    ).reshape(-1, 9)
    fi = np.column_stack(
        [scene.pole_material.astype(np.int64), np.full(P, CLASS_POLE), np.zeros(P), np.zeros(P)]
    ).reshape(-1, 4)
    return fr, fi


def _log_frusta(scene: Scene):
    nl = scene.log_xyz.shape[0]
    la = np.radians(scene.log_azimuth_deg)
    half = 0.5 * scene.log_length_m
    p0 = scene.log_xyz[:, :2] - half[:, None] * np.column_stack([np.cos(la), np.sin(la)])
    p1 = scene.log_xyz[:, :2] + half[:, None] * np.column_stack([np.cos(la), np.sin(la)])
    z0 = terrain_height(scene, p0[:, 0], p0[:, 1]) + 0.6 * scene.log_radius_m
    z1 = terrain_height(scene, p1[:, 0], p1[:, 1]) + 0.6 * scene.log_radius_m
    v = np.column_stack([p1 - p0, z1 - z0]).reshape(-1, 3)
    vl = np.linalg.norm(v, axis=1) if nl else np.zeros(0)
    fr = np.column_stack(
        [
            p0,
            z0,
            v / np.maximum(vl, 1e-9)[:, None],
            vl,
            scene.log_radius_m,
            0.85 * scene.log_radius_m,
        ]
    ).reshape(-1, 9)
    fi = np.column_stack(
        [np.full(nl, MAT_LOG), np.full(nl, CLASS_LOW_VEG), np.zeros(nl), np.zeros(nl)]
    ).reshape(-1, 4)
    return fr, fi


def _volumes(scene: Scene, base: np.ndarray, axis: np.ndarray, seed: int):
    """Porous volumes: crowns then shrubs (densities and grid offsets from the seed)."""
    T = scene.n_trees
    cb = base + axis * scene.tree_crown_base_m[:, None]
    clen = scene.tree_height_m - scene.tree_crown_base_m + 0.4
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xC0105]))
    dens_c = rng.uniform(0.75, 0.95, T)
    crowns = np.column_stack(
        [cb, axis, clen, scene.tree_crown_radius_m, np.full(T, 0.32), dens_c,
         rng.random((T, 3)) * 0.32]
    ).reshape(-1, 13)  # fmt: skip
    crown_i = np.column_stack(
        [np.full(T, SHAPE_CONE), np.full(T, VOL_CROWN), np.full(T, CLASS_HIGH_VEG),
         np.arange(1, T + 1), scene.tree_species.astype(np.int64)]
    ).reshape(-1, 5)  # fmt: skip
    S = scene.shrub_xyz.shape[0]
    shrubs = np.column_stack(
        [scene.shrub_xyz, np.tile([0.0, 0.0, 1.0], (S, 1)), scene.shrub_height_m,
         scene.shrub_radius_m, np.full(S, 0.14), rng.uniform(0.6, 0.85, S),
         rng.random((S, 3)) * 0.14]
    ).reshape(-1, 13)  # fmt: skip
    shrub_i = np.column_stack(
        [np.full(S, SHAPE_ELLIPSOID), np.full(S, VOL_SHRUB), np.full(S, CLASS_LOW_VEG),
         np.zeros(S), np.zeros(S)]
    ).reshape(-1, 5)  # fmt: skip
    VF = np.ascontiguousarray(np.vstack([crowns, shrubs]), dtype=np.float64)
    VI = np.ascontiguousarray(np.vstack([crown_i, shrub_i]), dtype=np.int64)
    return VF, VI


def _terrain(scene: Scene):
    """``TW, TP``: the waves, and the plane with the waves' Lipschitz and amplitude bounds."""
    TW = np.ascontiguousarray(scene.terrain_waves, dtype=np.float64)
    gx, gy = scene.terrain_plane
    G = float(np.sum(np.abs(TW[:, 0]) * np.hypot(TW[:, 1], TW[:, 2])))
    TP = np.array([gx, gy, scene.terrain_z0, G * 1.02 + 1e-6, float(np.sum(np.abs(TW[:, 0])))])
    return TW, TP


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
            litter = fbm2(x / 2.5, y / 2.5, seed + 31)
            moss = fbm2(x / 4.0, y / 4.0, seed + 32)
            mid = fbm2(x / 0.6, y / 0.6, seed + 33)
            fleck = fbm2(x / 0.5, y / 0.5, seed + 34)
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


def _ground(scene: Scene, base: np.ndarray, axis: np.ndarray, seed: int):
    """``GC, GR``: soil / litter / needle litter / moss, and the light (shadow) map."""
    T = scene.n_trees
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
    return GC, np.array([x0, x0, cell, 0.0])


def _bounds(b, a, L, R):
    """Bounding circles (scene frame) and z ranges of segments b -> b + a L of radius R."""
    e = b + a * L[:, None]
    c = 0.5 * (b[:, :2] + e[:, :2])
    rad = 0.5 * np.hypot(e[:, 0] - b[:, 0], e[:, 1] - b[:, 1]) + R
    zmin = np.minimum(b[:, 2], e[:, 2]) - R
    zmax = np.maximum(b[:, 2], e[:, 2]) + R
    return np.column_stack([c, rad, zmin, zmax])


def pack_scene(scene: Scene) -> PackedScene:
    """Flatten ``scene`` into the arrays the kernels take (see :class:`PackedScene`).

    Notes
    -----
    Memory: the ground raster is (2 (R + 12) / 0.25)^2 x 4 float32 (about 2.8 MB for R = 40 m).
    """
    seed = int(scene.seed)
    axis = scene.tree_axis()
    base = np.column_stack([scene.tree_xy, scene.tree_base_z]).reshape(-1, 3)
    parts = [_stem_frusta(scene, base, axis), _pole_frusta(scene), _log_frusta(scene)]
    FR = np.ascontiguousarray(np.vstack([p[0] for p in parts]), dtype=np.float64)
    FI = np.ascontiguousarray(np.vstack([p[1] for p in parts]), dtype=np.int64)
    VF, VI = _volumes(scene, base, axis, seed)
    TW, TP = _terrain(scene)
    GC, GR = _ground(scene, base, axis, seed)
    bf = _bounds(FR[:, :3], FR[:, 3:6], FR[:, 6], np.maximum(FR[:, 7], FR[:, 8]))
    bv = _bounds(VF[:, :3], VF[:, 3:6], VF[:, 6], VF[:, 7])
    BOUND = np.vstack(
        [
            np.column_stack([np.zeros(len(FR)), np.arange(len(FR)), bf]),
            np.column_stack([np.ones(len(VF)), np.arange(len(VF)), bv]),
        ]
    )
    return PackedScene(
        FR=FR, FI=FI, VF=VF, VI=VI, TW=TW, TP=TP, GC=GC, GR=GR,
        SUN=np.ascontiguousarray(scene.sun_direction, dtype=np.float64), MAT=MATERIALS,
        seed=np.int64(seed & M32), BOUND=BOUND,
    )  # fmt: skip


def cull_table(packed: PackedScene, origin: np.ndarray) -> CullTable:
    """Culling table seen from ``origin`` (scene frame), sorted by horizontal near distance."""
    B = packed.BOUND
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
    return CullTable(
        np.ascontiguousarray(B[order, 0].astype(np.int64)),
        np.ascontiguousarray(B[order, 1].astype(np.int64)),
        np.ascontiguousarray(CF[order]),
    )
