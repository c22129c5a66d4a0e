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
from dataclasses import dataclass, field, replace

import numpy as np

from cubeseg.errors import ConfigError
from cubeseg.synthetic.checks import assign, number_pair, seed_value

__all__ = [
    "SPECIES",
    "Scene",
    "SceneSettings",
    "make_scene",
    "terrain_height",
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


def _pair(name: str, value) -> tuple[float, float]:
    lo, hi = number_pair(
        "synthetic setting", name, value, f"two numbers [low, high]; write e.g. {name}: [10, 60]"
    )
    if lo > hi or lo <= 0:
        raise ConfigError(
            f"synthetic setting {name}={value!r}: expected 0 < low <= high; "
            "swap or correct the two values"
        )
    return lo, hi


@dataclass(frozen=True)
class SceneSettings:
    """The settings of a procedural forest scene, checked and normalised on creation.

    The scene keys of the config schema's ``synthetic_scan`` with their defaults; a bad
    value raises :class:`~cubeseg.errors.ConfigError` naming the key.

    Attributes
    ----------
    plot_radius_m
        Radius of the plot (trees, shrubs and logs from the plot's own seeds).
    outer_radius_m
        The forest continues around the plot up to this radius (``None``: it ends at the
        plot's edge, :attr:`forest_radius_m`). The ring's trees, shrubs and logs come from
        seeds of their own, so the plot's objects do not move when it changes; its trees
        follow the plot's (ids ``T_plot + 1 ..``).
    tree_density_per_ha, dbh_range_cm, height_range_m, max_lean_deg
        Trees: mean density, DBH range, height range (correlated with the DBH), largest
        lean from vertical (0..30).
    shrub_density_per_ha, n_poles
        Understory shrubs per hectare; artificial poles within 15 m of the centre.
    slope_deg, terrain_noise_m
        Terrain slope (0..30) and the standard deviation of its waves.
    """

    plot_radius_m: float = 40.0
    outer_radius_m: float | None = None
    tree_density_per_ha: float = 420.0
    dbh_range_cm: tuple[float, float] = (10, 60)
    height_range_m: tuple[float, float] = (10, 30)
    max_lean_deg: float = 4.0
    shrub_density_per_ha: float = 600.0
    n_poles: int = 3
    slope_deg: float = 5.0
    terrain_noise_m: float = 0.3

    def __post_init__(self) -> None:
        plot = self.plot_radius_m
        if not plot > 0:
            raise ConfigError(f"synthetic setting plot_radius_m={plot!r}: expected > 0")
        outer = plot if self.outer_radius_m is None else self.outer_radius_m
        if not outer >= plot:
            raise ConfigError(
                f"synthetic setting outer_radius_m={self.outer_radius_m!r}: expected >= "
                f"plot_radius_m ({plot!r}); the forest around the plot reaches at least its edge"
            )
        for name in ("tree_density_per_ha", "shrub_density_per_ha", "terrain_noise_m", "n_poles"):
            if getattr(self, name) < 0:
                raise ConfigError(
                    f"synthetic setting {name}={getattr(self, name)!r}: expected >= 0"
                )
        if not 0 <= self.max_lean_deg <= 30:
            raise ConfigError(
                f"synthetic setting max_lean_deg={self.max_lean_deg!r}: expected 0..30"
            )
        if not 0 <= self.slope_deg <= 30:
            raise ConfigError(f"synthetic setting slope_deg={self.slope_deg!r}: expected 0..30")
        normalised = {
            "plot_radius_m": float(plot),
            "outer_radius_m": None if self.outer_radius_m is None else float(outer),
            "tree_density_per_ha": float(self.tree_density_per_ha),
            "dbh_range_cm": _pair("dbh_range_cm", self.dbh_range_cm),
            "height_range_m": _pair("height_range_m", self.height_range_m),
            "max_lean_deg": float(self.max_lean_deg),
            "shrub_density_per_ha": float(self.shrub_density_per_ha),
            "n_poles": int(self.n_poles),
            "slope_deg": float(self.slope_deg),
            "terrain_noise_m": float(self.terrain_noise_m),
        }
        assign(self, normalised)

    @property
    def forest_radius_m(self) -> float:
        """How far the forest goes: ``outer_radius_m``, or the plot's edge when ``None``."""
        return self.plot_radius_m if self.outer_radius_m is None else self.outer_radius_m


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
    settings
        The :class:`SceneSettings` the scene was drawn with.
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
    settings: SceneSettings = field(default_factory=SceneSettings)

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
    return _terrain_z(scene.terrain_plane, scene.terrain_waves, scene.terrain_z0, x, y)


def _terrain_z(plane, waves: np.ndarray, z0: float, x, y) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    gx, gy = plane
    z = gx * x + gy * y - z0
    for a, kx, ky, ph in waves:
        z = z + a * np.cos(kx * x + ky * y + ph)
    return z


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
    s: SceneSettings,
    inner: float,
    outer: float,
    fixed_xy: np.ndarray | None = None,
    fixed_dbh: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Trees of the disc (or annulus ``inner..outer``) at the density of ``s``."""
    area_ha = math.pi * (outer**2 - inner**2) / 1e4
    n = int(rng.poisson(s.tree_density_per_ha * area_ha))
    dlo, dhi = s.dbh_range_cm
    hlo, hhi = s.height_range_m
    dbh = rng.uniform(dlo, dhi, n) / 100.0
    # Height correlates with DBH (plus scatter), clipped to the range.
    rel = (dbh * 100 - dlo) / max(dhi - dlo, 1e-9)
    height = hlo + (hhi - hlo) * np.clip(0.75 * rel + 0.25 * rng.random(n), 0, 1)
    height = np.maximum(height, 3.0)
    xy = _place_trees(rng, n, outer, dbh, inner=inner, fixed_xy=fixed_xy, fixed_dbh=fixed_dbh)
    lean = s.max_lean_deg * np.sqrt(rng.random(n))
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
    rng: np.random.Generator, s: SceneSettings, inner: float, outer: float, txy: np.ndarray, dbh
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shrub centres (x, y), radii and heights in the disc or annulus, clear of stems."""
    area_ha = math.pi * (outer**2 - inner**2) / 1e4
    n = int(rng.poisson(s.shrub_density_per_ha * area_ha))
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


def _draw_terrain(rng: np.random.Generator, s: SceneSettings):
    """A plane of the given slope plus a few cosine waves: ``(plane, waves, z0)``."""
    slope_az = rng.random() * 2 * np.pi
    g = math.tan(math.radians(s.slope_deg))
    plane = (g * math.cos(slope_az), g * math.sin(slope_az))
    wavelengths = np.array([31.0, 17.0, 9.0, 4.5])
    weights = np.array([1.0, 0.7, 0.45, 0.25])
    amps = s.terrain_noise_m * weights / np.sqrt(np.sum(weights**2) / 2.0)
    dirs = rng.random(len(wavelengths)) * 2 * np.pi
    k = 2 * np.pi / wavelengths
    waves = np.column_stack(
        [amps, k * np.cos(dirs), k * np.sin(dirs), rng.random(len(k)) * 2 * np.pi]
    )
    z0 = float(np.sum(waves[:, 0] * np.cos(waves[:, 3])))
    return plane, waves, z0


def _buried_base_z(ground, xy: np.ndarray, dbh: np.ndarray) -> np.ndarray:
    """Stem base z: 0.3 m below the lowest terrain point of the base disc."""
    if not xy.shape[0]:
        return np.zeros(0)
    r_base = 0.5 * dbh * 1.3
    zs = [
        ground(xy[:, 0] + r_base * c, xy[:, 1] + r_base * sn)
        for c, sn in ((1, 0), (-1, 0), (0, 1), (0, -1), (0, 0))
    ]
    return np.min(zs, axis=0) - 0.3


def _draw_poles(rng: np.random.Generator, n: int, radius: float, ground) -> dict:
    """Poles: thin, straight, vertical, grey or wooden-brown, 3-15 m from the centre."""
    pxy = _disc_points(rng, n, min(radius, 15.0) * 0.95)
    pxy = pxy * np.maximum(3.0 / np.maximum(np.hypot(pxy[:, 0], pxy[:, 1]), 1e-9), 1.0)[:, None]
    return {
        "pole_xy": pxy,
        "pole_radius_m": rng.uniform(0.04, 0.1, n),
        "pole_height_m": rng.uniform(2.0, 6.0, n),
        "pole_material": rng.choice(np.array([MAT_POLE_GREY, MAT_POLE_WOOD], dtype=np.int8), n),
        "pole_base_z": ground(pxy[:, 0], pxy[:, 1]) - 0.5,
    }


def _sun_direction(rng: np.random.Generator) -> np.ndarray:
    """Unit vector towards the sun: 35..60 deg elevation, any azimuth."""
    el = math.radians(rng.uniform(35.0, 60.0))
    az = rng.random() * 2 * np.pi
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def _concat(parts: list[tuple]) -> list[np.ndarray]:
    """The plot's and the ring's arrays, column by column."""
    return [np.concatenate(cols) for cols in zip(*parts, strict=True)]


def make_scene(seed: int, settings: SceneSettings | None = None, /, **keywords) -> Scene:
    """Draw a procedural conifer forest plot from ``seed``.

    Parameters
    ----------
    seed
        Scene seed (same seed and settings -> identical scene).
    settings
        The scene settings (:class:`SceneSettings`; its defaults when omitted).
    **keywords
        Fields of :class:`SceneSettings` given one by one (they replace those of
        ``settings``), e.g. ``make_scene(3, outer_radius_m=90.0)``.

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
    seed = seed_value("synthetic setting", seed)
    s = SceneSettings(**keywords) if settings is None else replace(settings, **keywords)
    ss = np.random.SeedSequence([seed, 0x5CE4E])
    r_terrain, r_trees, r_shrubs, r_poles, r_logs, r_sun = (
        np.random.default_rng(c) for c in ss.spawn(6)
    )
    # The ring around the plot: children spawned after the plot's, so the plot keeps its
    # objects whatever the outer radius.
    r_ring_trees, r_ring_shrubs, r_ring_logs = (np.random.default_rng(c) for c in ss.spawn(3))
    radius = s.plot_radius_m
    outer = s.forest_radius_m
    ring = outer > radius
    plane, waves, z0 = _draw_terrain(r_terrain, s)

    def ground(x, y):
        return _terrain_z(plane, waves, z0, x, y)

    # Trees: the plot's, then the ring's (spaced from the plot's).
    trees = _draw_trees(r_trees, s, 0.0, radius)
    if ring:
        more = _draw_trees(r_ring_trees, s, radius, outer, trees["xy"], trees["dbh"])
        trees = {key: np.concatenate([trees[key], more[key]]) for key in trees}
    xy, dbh = trees["xy"], trees["dbh"]
    # Shrubs (clumps, clear of stems) and fallen logs (litter objects).
    shrubs = [_draw_shrubs(r_shrubs, s, 0.0, radius, xy, dbh)]
    logs = [_draw_logs(r_logs, 0.0, radius)]
    if ring:
        shrubs.append(_draw_shrubs(r_ring_shrubs, s, radius, outer, xy, dbh))
        logs.append(_draw_logs(r_ring_logs, radius, outer))
    sxy, shrub_r, shrub_h = _concat(shrubs)
    sxy = sxy.reshape(-1, 2)
    lxy, log_az, log_len, log_r = _concat(logs)
    lxy = lxy.reshape(-1, 2)
    return Scene(
        seed=seed,
        plot_radius_m=radius,
        outer_radius_m=outer,
        terrain_plane=plane,
        terrain_waves=waves,
        terrain_z0=z0,
        tree_xy=xy,
        tree_base_z=_buried_base_z(ground, xy, dbh),
        tree_dbh_m=dbh,
        tree_height_m=trees["height"],
        tree_lean_deg=trees["lean"],
        tree_lean_azimuth_deg=trees["lean_az"],
        tree_species=trees["species"],
        tree_crown_base_m=trees["crown_base"],
        tree_crown_radius_m=trees["crown_radius"],
        shrub_xyz=np.column_stack([sxy, ground(sxy[:, 0], sxy[:, 1]) - 0.1]),
        shrub_radius_m=shrub_r,
        shrub_height_m=shrub_h,
        **_draw_poles(r_poles, s.n_poles, radius, ground),
        log_xyz=np.column_stack([lxy, ground(lxy[:, 0], lxy[:, 1]) + 0.5 * log_r]),
        log_azimuth_deg=log_az,
        log_length_m=log_len,
        log_radius_m=log_r,
        sun_direction=_sun_direction(r_sun),
        settings=s,
    )
