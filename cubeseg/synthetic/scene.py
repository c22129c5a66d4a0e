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
        Radius of the plot around ``(0, 0)``; poles stand within 15 m of it.
    outer_radius_m
        Trees, shrubs and logs continue beyond the plot up to this radius (the same
        forest, drawn from seeds of their own, so that the plot does not change with it).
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
    outer_radius_m: float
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

    def tree_ground_xyz(self) -> np.ndarray:
        """``(T, 3)`` point where each stem axis meets the terrain (scene frame)."""
        axis = self.tree_axis()
        base = np.column_stack([self.tree_xy, self.tree_base_z])
        # Fixed point of s = (terrain(base + s axis) - base_z) / axis_z (leans <= 30 deg,
        # terrain slopes <= 30 deg: a contraction; 6 steps reach well below a millimetre).
        s = np.zeros(self.n_trees)
        for _ in range(6):
            p = base + axis * s[:, None]
            s = (terrain_height(self, p[:, 0], p[:, 1]) - self.tree_base_z) / axis[:, 2]
        return base + axis * s[:, None]

    def _s_ground(self) -> np.ndarray:
        """Distance along each axis from its buried base to the terrain."""
        return (self.tree_ground_xyz()[:, 2] - self.tree_base_z) / self.tree_axis()[:, 2]

    def tree_breast_height_xyz(self) -> np.ndarray:
        """``(T, 3)`` stem axis point 1.3 m (vertically) above its ground point (scene frame)."""
        axis = self.tree_axis()
        along = self._s_ground() + BREAST_HEIGHT_M / axis[:, 2]
        return np.column_stack([self.tree_xy, self.tree_base_z]) + axis * along[:, None]

    def tree_r0(self) -> np.ndarray:
        """``(T,)`` stem radius at the base so that the radius at breast height is dbh / 2."""
        s_bh = self._s_ground() + BREAST_HEIGHT_M / self.tree_axis()[:, 2]
        return 0.5 * self.tree_dbh_m / (1.0 - s_bh / self.tree_height_m)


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
    outer_radius_m: float | None = None,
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
    outer = plot_radius_m if outer_radius_m is None else outer_radius_m
    if not outer >= plot_radius_m:
        raise ConfigError(
            f"synthetic setting outer_radius_m={outer_radius_m!r}: expected >= plot_radius_m "
            f"({plot_radius_m!r}); the forest around the plot reaches at least its edge"
        )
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
        "outer_radius_m": float(outer),
        "tree_density_per_ha": float(tree_density_per_ha),
        "dbh_range_cm": _pair("dbh_range_cm", dbh_range_cm),
        "height_range_m": _pair("height_range_m", height_range_m),
        "max_lean_deg": float(max_lean_deg),
        "shrub_density_per_ha": float(shrub_density_per_ha),
        "n_poles": int(n_poles),
        "slope_deg": float(slope_deg),
        "terrain_noise_m": float(terrain_noise_m),
    }


def _disc_points(rng: np.random.Generator, n: int, radius: float, inner: float = 0.0) -> np.ndarray:
    """``n`` points uniform in the disc (or the annulus ``inner <= r <= radius``)."""
    r = np.sqrt(inner**2 + (radius**2 - inner**2) * rng.random(n))
    a = rng.random(n) * 2 * np.pi
    return np.column_stack([r * np.cos(a), r * np.sin(a)])


def _place_trees(
    rng: np.random.Generator,
    n: int,
    radius: float,
    dbh: np.ndarray,
    *,
    inner: float = 0.0,
    fixed_xy: np.ndarray | None = None,
    fixed_dbh: np.ndarray | None = None,
) -> np.ndarray:
    """Poisson-ish placement with a minimum spacing that grows with the stem size.

    Trees go into the disc of ``radius`` (the annulus from ``inner`` when given) and keep
    their spacing from each other and from the already placed ``fixed_xy`` trees.
    """
    cap = n + (0 if fixed_xy is None else fixed_xy.shape[0])
    out = np.empty((cap, 2))
    sizes = np.empty(cap)
    m = 0
    if fixed_xy is not None and fixed_xy.shape[0]:
        m = fixed_xy.shape[0]
        out[:m] = fixed_xy
        sizes[:m] = fixed_dbh
    start = m
    for i in range(n):
        for _ in range(30):
            p = _disc_points(rng, 1, radius, inner)
            min_d = 1.2 + 2.0 * dbh[i]
            if np.hypot(p[0, 0], p[0, 1]) < _CLEAR_M + dbh[i]:
                continue  # keep the scanner station clear
            if m == 0:
                break
            d = np.hypot(out[:m, 0] - p[0, 0], out[:m, 1] - p[0, 1])
            if np.all(d > min_d + 2.0 * sizes[:m]):
                break
        out[m] = p[0]
        sizes[m] = dbh[i]
        m += 1
    return out[start:m]


def _draw_trees(
    rng: np.random.Generator,
    s: dict,
    inner: float,
    outer: float,
    fixed_xy: np.ndarray | None = None,
    fixed_dbh: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Trees of the disc (or annulus ``inner..outer``) at the density of ``s``."""
    area_ha = math.pi * (outer**2 - inner**2) / 1e4
    n = int(rng.poisson(s["tree_density_per_ha"] * area_ha))
    dlo, dhi = s["dbh_range_cm"]
    hlo, hhi = s["height_range_m"]
    dbh = rng.uniform(dlo, dhi, n) / 100.0
    # Height correlates with DBH (plus scatter), clipped to the range.
    rel = (dbh * 100 - dlo) / max(dhi - dlo, 1e-9)
    height = hlo + (hhi - hlo) * np.clip(0.75 * rel + 0.25 * rng.random(n), 0, 1)
    height = np.maximum(height, 3.0)
    xy = _place_trees(rng, n, outer, dbh, inner=inner, fixed_xy=fixed_xy, fixed_dbh=fixed_dbh)
    lean = s["max_lean_deg"] * np.sqrt(rng.random(n))
    lean_az = rng.random(n) * 360.0
    species = rng.integers(0, len(SPECIES), n).astype(np.int8)
    crown_base = height * rng.uniform(0.35, 0.6, n)
    crown_radius = np.clip(
        (0.12 + 0.06 * rng.random(n)) * (height - crown_base) + 6.0 * dbh, 1.0, 4.5
    )
    return {
        "xy": xy.reshape(-1, 2),
        "dbh": dbh,
        "height": height,
        "lean": lean,
        "lean_az": lean_az,
        "species": species,
        "crown_base": crown_base,
        "crown_radius": crown_radius,
    }


def _draw_shrubs(
    rng: np.random.Generator, s: dict, inner: float, outer: float, txy: np.ndarray, dbh
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shrub centres (x, y), radii and heights in the disc or annulus, clear of stems."""
    area_ha = math.pi * (outer**2 - inner**2) / 1e4
    n = int(rng.poisson(s["shrub_density_per_ha"] * area_ha))
    sxy = _disc_points(rng, n, outer, inner)
    shrub_r = rng.uniform(0.3, 1.1, n)
    shrub_h = rng.uniform(0.4, 1.6, n)
    keep = np.hypot(sxy[:, 0], sxy[:, 1]) - shrub_r > _CLEAR_M
    if txy.shape[0] and n:
        d = np.hypot(sxy[:, None, 0] - txy[None, :, 0], sxy[:, None, 1] - txy[None, :, 1])
        keep &= np.min(d - dbh[None, :], axis=1) > 0.6
    return sxy[keep], shrub_r[keep], shrub_h[keep]


def _draw_logs(
    rng: np.random.Generator, inner: float, outer: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fallen logs (centre x, y, azimuth, length, radius) in the disc or annulus."""
    area_ha = math.pi * (outer**2 - inner**2) / 1e4
    n = int(rng.poisson(25.0 * area_ha))
    lxy = _disc_points(rng, n, outer, inner)
    log_az = rng.random(n) * 360.0
    log_len = rng.uniform(1.5, 6.0, n)
    log_r = rng.uniform(0.05, 0.18, n)
    keep = np.hypot(lxy[:, 0], lxy[:, 1]) > 0.5 * log_len + _CLEAR_M
    return lxy[keep], log_az[keep], log_len[keep], log_r[keep]


def make_scene(
    seed: int,
    *,
    plot_radius_m: float = 40.0,
    outer_radius_m: float | None = None,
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
    plot_radius_m
        Radius of the plot (trees, shrubs and logs from the plot's own seeds).
    outer_radius_m
        The forest continues around the plot up to this radius (``None``: it ends at the
        plot's edge). The ring's trees, shrubs and logs come from seeds of their own, so
        the plot's objects do not move when it changes; its trees follow the plot's
        (ids ``T_plot + 1 ..``).
    tree_density_per_ha, dbh_range_cm, height_range_m, max_lean_deg,
    shrub_density_per_ha, n_poles, slope_deg, terrain_noise_m
        As in the config schema ``synthetic_scan``.

    Returns
    -------
    Scene
        Trees (positions, DBH, heights, lean, species, crowns), shrubs, poles,
        fallen logs, terrain parameters and sun direction.

    Notes
    -----
    Memory is O(number of objects) (about 850 trees, 1,200 shrubs and 50 logs within
    80 m at the defaults).
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError(f"synthetic setting seed={seed!r}: expected an integer >= 0")
    s = validate_scene_settings(
        plot_radius_m=plot_radius_m,
        outer_radius_m=outer_radius_m,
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
    # The ring around the plot: children spawned after the plot's, so the plot keeps its
    # objects whatever the outer radius.
    r_ring_trees, r_ring_shrubs, r_ring_logs = (np.random.default_rng(c) for c in ss.spawn(3))
    radius = s["plot_radius_m"]
    outer = s["outer_radius_m"]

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

    # Trees: the plot's, then the ring's (spaced from the plot's).
    trees = _draw_trees(r_trees, s, 0.0, radius)
    if outer > radius:
        ring = _draw_trees(r_ring_trees, s, radius, outer, trees["xy"], trees["dbh"])
        trees = {key: np.concatenate([trees[key], ring[key]]) for key in trees}
    xy, dbh = trees["xy"], trees["dbh"]
    n_trees = xy.shape[0]

    scene = Scene(
        seed=int(seed),
        plot_radius_m=radius,
        outer_radius_m=outer,
        terrain_plane=plane,
        terrain_waves=waves,
        terrain_z0=z0,
        tree_xy=xy,
        tree_base_z=np.zeros(n_trees),
        tree_dbh_m=dbh,
        tree_height_m=trees["height"],
        tree_lean_deg=trees["lean"],
        tree_lean_azimuth_deg=trees["lean_az"],
        tree_species=trees["species"],
        tree_crown_base_m=trees["crown_base"],
        tree_crown_radius_m=trees["crown_radius"],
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
    parts = [_draw_shrubs(r_shrubs, s, 0.0, radius, xy, dbh)]
    if outer > radius:
        parts.append(_draw_shrubs(r_ring_shrubs, s, radius, outer, xy, dbh))
    sxy = np.concatenate([p[0] for p in parts]).reshape(-1, 2)
    scene.shrub_radius_m = np.concatenate([p[1] for p in parts])
    scene.shrub_height_m = np.concatenate([p[2] for p in parts])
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
    logs = [_draw_logs(r_logs, 0.0, radius)]
    if outer > radius:
        logs.append(_draw_logs(r_ring_logs, radius, outer))
    lxy = np.concatenate([p[0] for p in logs]).reshape(-1, 2)
    scene.log_azimuth_deg = np.concatenate([p[1] for p in logs])
    scene.log_length_m = np.concatenate([p[2] for p in logs])
    scene.log_radius_m = np.concatenate([p[3] for p in logs])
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
