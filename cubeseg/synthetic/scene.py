"""Seeded procedural conifer forest scenes.

A :class:`Scene` holds the ground truth of one procedural forest plot in a
*scene frame*: metres, z up, the plot centre at ``(0, 0)`` and the terrain
height at the plot centre at ``z = 0``. The sensors in
:mod:`cubeseg.synthetic.scanner` and :mod:`cubeseg.synthetic.camera` ray-cast
it through the numba kernels in :mod:`cubeseg.synthetic.raycast`.

Every random draw comes from :class:`numpy.random.SeedSequence` children of
the scene seed, one child per kind of object, so changing e.g. the shrub
density does not move the trees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from cubeseg.errors import ConfigError

__all__ = [
    "SPECIES",
    "Scene",
    "make_scene",
    "terrain_height",
    "validate_scene_settings",
]

#: Species-like bark presets, index = value of :attr:`Scene.tree_species`.
SPECIES: tuple[str, ...] = ("cedar", "cypress", "pine")

# Kinds of frustum (solid, tapered cylinder) objects; index into the material table.
MAT_CEDAR, MAT_CYPRESS, MAT_PINE, MAT_POLE_GREY, MAT_POLE_WOOD, MAT_LOG = range(6)
# Kinds of porous volumes.
VOL_CROWN, VOL_SHRUB = 0, 1
# Shapes of porous volumes.
SHAPE_CONE, SHAPE_ELLIPSOID = 0, 1

# ASPRS classes used in the synthetic LAZ.
CLASS_GROUND, CLASS_LOW_VEG, CLASS_HIGH_VEG, CLASS_POLE = 2, 3, 5, 64

BREAST_HEIGHT_M = 1.3
# Radius around the plot centre (the scanner station) kept free of stems and shrubs.
_CLEAR_M = 1.5


@dataclass
class Scene:
    """Ground truth of one procedural forest plot (scene frame, metres).

    Attributes
    ----------
    seed
        Scene seed.
    plot_radius_m
        Trees, shrubs, poles and logs lie within this radius of ``(0, 0)``.
    terrain_plane
        ``(gx, gy)``: gradient of the planar part of the terrain (slope).
    terrain_waves
        ``(K, 4)`` float64 ``amplitude, kx, ky, phase`` of the cosine waves
        added to the plane; terrain ``z = gx x + gy y + sum a cos(kx x + ky y + phase) - z0``.
    terrain_z0
        Constant making the terrain height 0 at the plot centre.
    tree_xy
        ``(T, 2)`` stem base centres (x, y). Tree ``i`` has ``tree_id = i + 1``.
    tree_base_z
        ``(T,)`` z of the stem base (slightly below the terrain).
    tree_dbh_m, tree_height_m
        ``(T,)`` diameter at breast height (1.3 m along the stem) and total height.
    tree_lean_deg, tree_lean_azimuth_deg
        ``(T,)`` lean of the stem axis from vertical and its direction.
    tree_species
        ``(T,)`` int8 index into :data:`SPECIES`.
    tree_crown_base_m, tree_crown_radius_m
        ``(T,)`` crown base (distance along the stem) and crown radius at its base.
    shrub_xyz, shrub_radius_m, shrub_height_m
        Understory shrubs: centre of the ellipsoid base on the ground, horizontal
        radius and height.
    pole_xy, pole_base_z, pole_radius_m, pole_height_m, pole_material
        Artificial poles (gt_label 0, ASPRS class 64).
    log_xyz, log_azimuth_deg, log_length_m, log_radius_m
        Fallen logs lying on the ground (litter objects, class 3).
    sun_direction
        Unit vector towards the sun.
    """

    seed: int
    plot_radius_m: float
    terrain_plane: tuple[float, float]
    terrain_waves: np.ndarray
    terrain_z0: float
    tree_xy: np.ndarray
    tree_base_z: np.ndarray
    tree_dbh_m: np.ndarray
    tree_height_m: np.ndarray
    tree_lean_deg: np.ndarray
    tree_lean_azimuth_deg: np.ndarray
    tree_species: np.ndarray
    tree_crown_base_m: np.ndarray
    tree_crown_radius_m: np.ndarray
    shrub_xyz: np.ndarray
    shrub_radius_m: np.ndarray
    shrub_height_m: np.ndarray
    pole_xy: np.ndarray
    pole_base_z: np.ndarray
    pole_radius_m: np.ndarray
    pole_height_m: np.ndarray
    pole_material: np.ndarray
    log_xyz: np.ndarray
    log_azimuth_deg: np.ndarray
    log_length_m: np.ndarray
    log_radius_m: np.ndarray
    sun_direction: np.ndarray
    settings: dict = field(default_factory=dict)

    @property
    def n_trees(self) -> int:
        """Number of trees (tree ids run from 1 to ``n_trees``)."""
        return int(self.tree_xy.shape[0])

    @property
    def tree_id(self) -> np.ndarray:
        """``(T,)`` int32 tree ids as written to the LAZ ``tree_id`` dimension."""
        return np.arange(1, self.n_trees + 1, dtype=np.int32)

    def tree_axis(self) -> np.ndarray:
        """``(T, 3)`` unit stem axis vectors (leaning)."""
        lean = np.radians(self.tree_lean_deg)
        az = np.radians(self.tree_lean_azimuth_deg)
        return np.stack(
            [np.sin(lean) * np.cos(az), np.sin(lean) * np.sin(az), np.cos(lean)], axis=1
        )

    def tree_breast_height_xyz(self) -> np.ndarray:
        """``(T, 3)`` stem axis point 1.3 m above the terrain at the base (scene frame)."""
        ground = terrain_height(self, self.tree_xy[:, 0], self.tree_xy[:, 1])
        axis = self.tree_axis()
        along = (ground + BREAST_HEIGHT_M - self.tree_base_z) / axis[:, 2]
        return np.column_stack([self.tree_xy, self.tree_base_z]) + axis * along[:, None]

    def tree_r0(self) -> np.ndarray:
        """``(T,)`` stem radius at the base so that the radius at breast height is dbh / 2."""
        h = self.tree_height_m
        ground = terrain_height(self, self.tree_xy[:, 0], self.tree_xy[:, 1])
        s_bh = (ground + BREAST_HEIGHT_M - self.tree_base_z) / self.tree_axis()[:, 2]
        return 0.5 * self.tree_dbh_m / (1.0 - s_bh / h)


def terrain_height(scene: Scene, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
    """Terrain height of ``scene`` at scene-frame ``(x, y)`` (vectorised)."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    gx, gy = scene.terrain_plane
    z = gx * x + gy * y - scene.terrain_z0
    for a, kx, ky, ph in scene.terrain_waves:
        z = z + a * np.cos(kx * x + ky * y + ph)
    return z


def _pair(name: str, value, *, positive: bool = True) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ConfigError(
            f"synthetic setting {name}={value!r}: expected two numbers [low, high]; "
            f"write e.g. {name}: [10, 60]"
        ) from None
    if lo > hi or (positive and lo <= 0):
        raise ConfigError(
            f"synthetic setting {name}={value!r}: expected 0 < low <= high; "
            "swap or correct the two values"
        )
    return lo, hi


def validate_scene_settings(
    *,
    plot_radius_m: float,
    tree_density_per_ha: float,
    dbh_range_cm,
    height_range_m,
    max_lean_deg: float,
    shrub_density_per_ha: float,
    n_poles: int,
    slope_deg: float,
    terrain_noise_m: float,
) -> dict:
    """Check scene settings and return them normalised (raises :class:`ConfigError`)."""
    if not plot_radius_m > 0:
        raise ConfigError(f"synthetic setting plot_radius_m={plot_radius_m!r}: expected > 0")
    for name, value in (
        ("tree_density_per_ha", tree_density_per_ha),
        ("shrub_density_per_ha", shrub_density_per_ha),
        ("terrain_noise_m", terrain_noise_m),
        ("n_poles", n_poles),
    ):
        if value < 0:
            raise ConfigError(f"synthetic setting {name}={value!r}: expected >= 0")
    if not 0 <= max_lean_deg <= 30:
        raise ConfigError(f"synthetic setting max_lean_deg={max_lean_deg!r}: expected 0..30")
    if not 0 <= slope_deg <= 30:
        raise ConfigError(f"synthetic setting slope_deg={slope_deg!r}: expected 0..30")
    return {
        "plot_radius_m": float(plot_radius_m),
        "tree_density_per_ha": float(tree_density_per_ha),
        "dbh_range_cm": _pair("dbh_range_cm", dbh_range_cm),
        "height_range_m": _pair("height_range_m", height_range_m),
        "max_lean_deg": float(max_lean_deg),
        "shrub_density_per_ha": float(shrub_density_per_ha),
        "n_poles": int(n_poles),
        "slope_deg": float(slope_deg),
        "terrain_noise_m": float(terrain_noise_m),
    }


def _disc_points(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    r = radius * np.sqrt(rng.random(n))
    a = rng.random(n) * 2 * np.pi
    return np.column_stack([r * np.cos(a), r * np.sin(a)])


def _place_trees(rng: np.random.Generator, n: int, radius: float, dbh: np.ndarray) -> np.ndarray:
    """Poisson-ish placement with a minimum spacing that grows with the stem size."""
    out = np.empty((0, 2))
    sizes: list[float] = []
    tries = 0
    for i in range(n):
        for _ in range(30):
            tries += 1
            p = _disc_points(rng, 1, radius)
            min_d = 1.2 + 2.0 * dbh[i]
            if np.hypot(p[0, 0], p[0, 1]) < _CLEAR_M + dbh[i]:
                continue  # keep the scanner station clear
            if out.shape[0] == 0:
                break
            d = np.hypot(out[:, 0] - p[0, 0], out[:, 1] - p[0, 1])
            if np.all(d > min_d + 2.0 * np.asarray(sizes)):
                break
        out = np.vstack([out, p])
        sizes.append(float(dbh[i]))
    return out


def make_scene(
    seed: int,
    *,
    plot_radius_m: float = 40.0,
    tree_density_per_ha: float = 420.0,
    dbh_range_cm=(10, 60),
    height_range_m=(10, 30),
    max_lean_deg: float = 4.0,
    shrub_density_per_ha: float = 600.0,
    n_poles: int = 3,
    slope_deg: float = 5.0,
    terrain_noise_m: float = 0.3,
) -> Scene:
    """Draw a procedural conifer forest plot from ``seed``.

    Parameters
    ----------
    seed
        Scene seed (same seed and settings -> identical scene).
    plot_radius_m, tree_density_per_ha, dbh_range_cm, height_range_m, max_lean_deg,
    shrub_density_per_ha, n_poles, slope_deg, terrain_noise_m
        As in the config schema ``synthetic_scan``.

    Returns
    -------
    Scene
        Trees (positions, DBH, heights, lean, species, crowns), shrubs, poles,
        fallen logs, terrain parameters and sun direction.

    Notes
    -----
    Memory is O(number of objects) (a few hundred at the defaults).
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError(f"synthetic setting seed={seed!r}: expected an integer >= 0")
    s = validate_scene_settings(
        plot_radius_m=plot_radius_m,
        tree_density_per_ha=tree_density_per_ha,
        dbh_range_cm=dbh_range_cm,
        height_range_m=height_range_m,
        max_lean_deg=max_lean_deg,
        shrub_density_per_ha=shrub_density_per_ha,
        n_poles=n_poles,
        slope_deg=slope_deg,
        terrain_noise_m=terrain_noise_m,
    )
    ss = np.random.SeedSequence([int(seed), 0x5CE4E])
    r_terrain, r_trees, r_shrubs, r_poles, r_logs, r_sun = (
        np.random.default_rng(c) for c in ss.spawn(6)
    )
    radius = s["plot_radius_m"]
    area_ha = math.pi * radius**2 / 1e4

    # Terrain: a plane of the given slope plus a few cosine waves.
    slope_az = r_terrain.random() * 2 * np.pi
    g = math.tan(math.radians(s["slope_deg"]))
    plane = (g * math.cos(slope_az), g * math.sin(slope_az))
    wavelengths = np.array([31.0, 17.0, 9.0, 4.5])
    weights = np.array([1.0, 0.7, 0.45, 0.25])
    amps = s["terrain_noise_m"] * weights / np.sqrt(np.sum(weights**2) / 2.0)
    dirs = r_terrain.random(len(wavelengths)) * 2 * np.pi
    k = 2 * np.pi / wavelengths
    waves = np.column_stack(
        [amps, k * np.cos(dirs), k * np.sin(dirs), r_terrain.random(len(k)) * 2 * np.pi]
    )
    z0 = float(np.sum(waves[:, 0] * np.cos(waves[:, 3])))

    # Trees.
    n_trees = int(r_trees.poisson(s["tree_density_per_ha"] * area_ha))
    dlo, dhi = s["dbh_range_cm"]
    hlo, hhi = s["height_range_m"]
    dbh = r_trees.uniform(dlo, dhi, n_trees) / 100.0
    # Height correlates with DBH (plus scatter), clipped to the range.
    rel = (dbh * 100 - dlo) / max(dhi - dlo, 1e-9)
    height = hlo + (hhi - hlo) * np.clip(0.75 * rel + 0.25 * r_trees.random(n_trees), 0, 1)
    height = np.maximum(height, 3.0)
    xy = _place_trees(r_trees, n_trees, radius, dbh)
    lean = s["max_lean_deg"] * np.sqrt(r_trees.random(n_trees))
    lean_az = r_trees.random(n_trees) * 360.0
    species = r_trees.integers(0, len(SPECIES), n_trees).astype(np.int8)
    crown_base = height * r_trees.uniform(0.35, 0.6, n_trees)
    crown_radius = np.clip(
        (0.12 + 0.06 * r_trees.random(n_trees)) * (height - crown_base) + 6.0 * dbh, 1.0, 4.5
    )

    scene = Scene(
        seed=int(seed),
        plot_radius_m=radius,
        terrain_plane=plane,
        terrain_waves=waves,
        terrain_z0=z0,
        tree_xy=xy.reshape(-1, 2),
        tree_base_z=np.zeros(n_trees),
        tree_dbh_m=dbh,
        tree_height_m=height,
        tree_lean_deg=lean,
        tree_lean_azimuth_deg=lean_az,
        tree_species=species,
        tree_crown_base_m=crown_base,
        tree_crown_radius_m=crown_radius,
        shrub_xyz=np.zeros((0, 3)),
        shrub_radius_m=np.zeros(0),
        shrub_height_m=np.zeros(0),
        pole_xy=np.zeros((0, 2)),
        pole_base_z=np.zeros(0),
        pole_radius_m=np.zeros(0),
        pole_height_m=np.zeros(0),
        pole_material=np.zeros(0, dtype=np.int8),
        log_xyz=np.zeros((0, 3)),
        log_azimuth_deg=np.zeros(0),
        log_length_m=np.zeros(0),
        log_radius_m=np.zeros(0),
        sun_direction=np.zeros(3),
        settings=dict(s, seed=int(seed)),
    )
    if n_trees:
        # Bury the base below the lowest terrain point of the base disc.
        r_base = 0.5 * dbh * 1.3
        zs = [
            terrain_height(scene, xy[:, 0] + r_base * c, xy[:, 1] + r_base * sn)
            for c, sn in ((1, 0), (-1, 0), (0, 1), (0, -1), (0, 0))
        ]
        scene.tree_base_z = np.min(zs, axis=0) - 0.3

    # Shrubs: clumps, avoid stems.
    n_shrubs = int(r_shrubs.poisson(s["shrub_density_per_ha"] * area_ha))
    sxy = _disc_points(r_shrubs, n_shrubs, radius)
    shrub_r = r_shrubs.uniform(0.3, 1.1, n_shrubs)
    shrub_h = r_shrubs.uniform(0.4, 1.6, n_shrubs)
    keep = np.hypot(sxy[:, 0], sxy[:, 1]) - shrub_r > _CLEAR_M
    if n_trees and n_shrubs:
        d = np.hypot(sxy[:, None, 0] - xy[None, :, 0], sxy[:, None, 1] - xy[None, :, 1])
        keep &= np.min(d - dbh[None, :], axis=1) > 0.6
    sxy, shrub_r, shrub_h = sxy[keep], shrub_r[keep], shrub_h[keep]
    n_shrubs = sxy.shape[0]
    scene.shrub_radius_m = shrub_r
    scene.shrub_height_m = shrub_h
    scene.shrub_xyz = np.column_stack([sxy, terrain_height(scene, sxy[:, 0], sxy[:, 1]) - 0.1])

    # Poles: thin, straight, vertical, grey or wooden-brown.
    n_p = s["n_poles"]
    pxy = _disc_points(r_poles, n_p, min(radius, 15.0) * 0.95)
    pxy = pxy * np.maximum(3.0 / np.maximum(np.hypot(pxy[:, 0], pxy[:, 1]), 1e-9), 1.0)[:, None]
    scene.pole_xy = pxy
    scene.pole_radius_m = r_poles.uniform(0.04, 0.1, n_p)
    scene.pole_height_m = r_poles.uniform(2.0, 6.0, n_p)
    scene.pole_material = r_poles.choice(
        np.array([MAT_POLE_GREY, MAT_POLE_WOOD], dtype=np.int8), n_p
    )
    scene.pole_base_z = terrain_height(scene, pxy[:, 0], pxy[:, 1]) - 0.5

    # Fallen logs: bark-brown cylinders lying on the ground (litter objects).
    n_logs = int(r_logs.poisson(25.0 * area_ha))
    lxy = _disc_points(r_logs, n_logs, radius)
    log_az = r_logs.random(n_logs) * 360.0
    log_len = r_logs.uniform(1.5, 6.0, n_logs)
    log_r = r_logs.uniform(0.05, 0.18, n_logs)
    keep = np.hypot(lxy[:, 0], lxy[:, 1]) > 0.5 * log_len + _CLEAR_M
    lxy = lxy[keep]
    scene.log_azimuth_deg = log_az[keep]
    scene.log_length_m = log_len[keep]
    scene.log_radius_m = log_r[keep]
    scene.log_xyz = np.column_stack(
        [lxy, terrain_height(scene, lxy[:, 0], lxy[:, 1]) + 0.5 * scene.log_radius_m]
    )

    # Sun: 35..60 deg elevation, any azimuth.
    el = math.radians(r_sun.uniform(35.0, 60.0))
    az = r_sun.random() * 2 * np.pi
    scene.sun_direction = np.array(
        [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
    )
    return scene
