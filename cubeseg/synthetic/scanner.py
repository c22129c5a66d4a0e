"""A simulated single-station tripod TLS (RIEGL VZ-400-like) scanning a procedural forest.

The scanner stands ``scanner_height_m`` above the terrain at the plot centre (or at
``station_xy_m``), turns
through 360 deg in azimuth in columns ``angular_step_deg`` apart and, per column, fires
rays from the lowest to the highest elevation of ``vertical_fov_deg`` in the same step.
Only rays that hit something within ``max_range_m`` give a point (no sky points).
Ranges get Gaussian noise of ``range_noise_m``. Points are written in scan order (column
by column, bottom to top) with increasing ``gps_time``, in the scanner's frame or, with
``frame: plot``, in the plot's frame with a simulated registration error
(:mod:`cubeseg.synthetic.registration`).
"""

from __future__ import annotations

import csv
import logging
import os
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields, replace

import laspy
import numpy as np

from cubeseg.errors import ConfigError
from cubeseg.io.files import atomic_output
from cubeseg.io.pose import write_station_pose
from cubeseg.synthetic import raycast
from cubeseg.synthetic.checks import assign, number_pair, seed_value
from cubeseg.synthetic.packing import CullTable, PackedScene, cull_table, pack_scene
from cubeseg.synthetic.registration import (
    Registration,
    check_frame,
    check_sigma,
    register_station,
)
from cubeseg.synthetic.scene import SPECIES, Scene, SceneSettings, make_scene, terrain_height
from cubeseg.synthetic.tlscamera import CAMERA_DEFAULTS, ScannerCamera, ShotImages, take_shots

__all__ = [
    "SCAN_DEFAULTS",
    "SCAN_FIELDS",
    "SCENE_DEFAULTS",
    "TREE_CSV_COLUMNS",
    "ScanSettings",
    "scan_geometry",
    "tree_table",
    "write_tree_table",
    "scan_ground_truth",
    "scan_synthetic",
    "write_synthetic_scan",
]

log = logging.getLogger(__name__)

#: Arrays returned by :func:`scan_synthetic` and their dtypes.
SCAN_FIELDS: dict[str, np.dtype] = {
    "x": np.dtype(np.float64),
    "y": np.dtype(np.float64),
    "z": np.dtype(np.float64),
    "intensity": np.dtype(np.uint16),
    "red": np.dtype(np.uint16),
    "green": np.dtype(np.uint16),
    "blue": np.dtype(np.uint16),
    "classification": np.dtype(np.uint8),
    "gps_time": np.dtype(np.float64),
    "gt_label": np.dtype(np.uint8),
    "tree_id": np.dtype(np.int32),
}

# Time per column and per ray in the simulated scan (s): ~VZ-400 line speed.
_COLUMN_PERIOD_S = 0.02
_RAYS_PER_CHUNK = 1_500_000


def _check_step(angular_step_deg) -> float:
    step = float(angular_step_deg)
    if not 0 < step <= 2:
        raise ConfigError(
            f"synthetic setting angular_step_deg={angular_step_deg!r}: expected 0 < step <= 2 "
            "(the paper's scans use 0.04)"
        )
    return step


def _check_fov(vertical_fov_deg) -> tuple[float, float]:
    lo, hi = number_pair(
        "synthetic setting", "vertical_fov_deg", vertical_fov_deg,
        "[low, high] in degrees, e.g. [-40, 60]",
    )  # fmt: skip
    if not -90 <= lo < hi <= 90:
        raise ConfigError(
            f"synthetic setting vertical_fov_deg={vertical_fov_deg!r}: expected "
            "-90 <= low < high <= 90"
        )
    return lo, hi


@dataclass(frozen=True)
class ScanSettings:
    """Every setting of a synthetic scan (the config schema's ``synthetic_scan``),
    checked and normalised on creation (a bad value raises
    :class:`~cubeseg.errors.ConfigError` naming the key).

    Attributes
    ----------
    seed
        Scene, scanner and camera seed.
    angular_step_deg
        Horizontal and vertical step (the paper's scans use 0.04).
    scene
        The forest (:class:`~cubeseg.synthetic.scene.SceneSettings`); its
        ``outer_radius_m: None`` becomes ``max_range_m``: the forest reaches as far as
        the scanner sees.
    scanner_height_m, heading_deg
        The station above the terrain; scene-frame azimuth of the scanner's x axis
        (``None`` draws it from the seed).
    station_xy_m
        Where the station stands, in the scene frame (m from the plot centre, within
        ``plot_radius_m``): scans of one seed from several stations see one forest, each
        in its own scanner frame unless ``frame`` is ``plot`` (the summary's
        ``scanner_origin_scene`` and ``heading_deg`` give the pose).
    frame
        ``"scanner"`` (each scan in its own scanner frame) or ``"plot"`` (the scene frame,
        shared by the stations of one seed, with a simulated registration error:
        :mod:`cubeseg.synthetic.registration`).
    registration_sigma_m, registration_sigma_deg
        Standard deviations of that error (``frame: plot`` only): translation per axis (m)
        and rotation about each of x, y and z (deg).
    vertical_fov_deg, range_noise_m, max_range_m
        Elevations scanned; Gaussian range noise; rays with no hit closer give no point.
    camera
        The scanner's camera (:class:`~cubeseg.synthetic.tlscamera.ScannerCamera`).
    """

    seed: int
    angular_step_deg: float = 0.1
    scene: SceneSettings = field(default_factory=SceneSettings)
    scanner_height_m: float = 1.5
    heading_deg: float | None = None
    station_xy_m: tuple[float, float] = (0.0, 0.0)
    frame: str = "scanner"
    registration_sigma_m: float = 0.003
    registration_sigma_deg: float = 0.003
    vertical_fov_deg: tuple[float, float] = (-40, 60)
    range_noise_m: float = 0.005
    max_range_m: float = 100.0
    camera: ScannerCamera = field(default_factory=ScannerCamera)

    def __post_init__(self) -> None:
        if not self.range_noise_m >= 0:
            raise ConfigError(
                f"synthetic setting range_noise_m={self.range_noise_m!r}: expected >= 0"
            )
        if not self.max_range_m > 0:
            raise ConfigError(f"synthetic setting max_range_m={self.max_range_m!r}: expected > 0")
        if not self.scanner_height_m > 0:
            raise ConfigError(
                f"synthetic setting scanner_height_m={self.scanner_height_m!r}: expected > 0"
            )
        station = number_pair("synthetic setting", "station_xy_m", self.station_xy_m,
                              "two numbers [x, y] (m)")  # fmt: skip
        scene = self.scene
        if not (np.all(np.isfinite(station)) and np.hypot(*station) <= scene.plot_radius_m):
            raise ConfigError(
                f"synthetic setting station_xy_m={list(self.station_xy_m)!r}: expected a "
                f"point within plot_radius_m ({scene.plot_radius_m} m) of the plot centre"
            )
        if scene.outer_radius_m is None:
            outer = max(float(self.max_range_m), scene.plot_radius_m)
            scene = replace(scene, outer_radius_m=outer)
        normalised = {
            "seed": seed_value("synthetic setting", self.seed),
            "angular_step_deg": _check_step(self.angular_step_deg),
            "scene": scene,
            "scanner_height_m": float(self.scanner_height_m),
            "heading_deg": None if self.heading_deg is None else float(self.heading_deg),
            "station_xy_m": station,
            "frame": check_frame(self.frame),
            "registration_sigma_m": check_sigma("registration_sigma_m", self.registration_sigma_m),
            "registration_sigma_deg": check_sigma(
                "registration_sigma_deg", self.registration_sigma_deg
            ),
            "vertical_fov_deg": _check_fov(self.vertical_fov_deg),
            "range_noise_m": float(self.range_noise_m),
            "max_range_m": float(self.max_range_m),
        }
        assign(self, normalised)

    @classmethod
    def from_config(cls, settings: Mapping) -> ScanSettings:
        """The settings of a config entry ``scans.<name>.synthetic`` (flat keys: ``seed``
        and :data:`SCAN_DEFAULTS`; missing keys take their defaults)."""
        unknown = sorted(set(settings) - {"seed"} - set(SCAN_DEFAULTS))
        if unknown:
            raise ConfigError(
                f"unknown synthetic scan setting(s) {', '.join(unknown)}; known settings: "
                f"seed, {', '.join(SCAN_DEFAULTS)}"
            )
        if "seed" not in settings:
            raise ConfigError("synthetic scan settings: seed is missing; add e.g. seed: 1")
        own = {f.name for f in fields(cls)} - {"scene", "camera"}
        return cls(
            **{k: v for k, v in settings.items() if k in own},
            scene=SceneSettings(**{k: v for k, v in settings.items() if k in SCENE_DEFAULTS}),
            camera=ScannerCamera.from_settings(settings),
        )


#: Scene settings (:class:`~cubeseg.synthetic.scene.SceneSettings`) and their defaults.
SCENE_DEFAULTS: dict[str, object] = {f.name: f.default for f in fields(SceneSettings)}


def _scan_defaults() -> dict[str, object]:
    out: dict[str, object] = {}
    for f in fields(ScanSettings):
        if f.name == "scene":
            out.update(SCENE_DEFAULTS)
        elif f.name == "camera":
            out.update(CAMERA_DEFAULTS)
        elif f.name != "seed":
            out[f.name] = f.default
    return out


#: Every setting of a synthetic scan besides ``seed`` (the config schema's
#: ``synthetic_scan``), with its default: scanner, scene and scanner camera.
SCAN_DEFAULTS: dict[str, object] = _scan_defaults()


def _settings(settings: ScanSettings | None, keywords: dict) -> ScanSettings:
    if settings is None:
        return ScanSettings.from_config(keywords)
    if keywords:
        raise TypeError(
            f"give the scan settings as a ScanSettings or as keywords, not both "
            f"(got {', '.join(sorted(keywords))} beside a ScanSettings)"
        )
    return settings


def scan_geometry(angular_step_deg: float, vertical_fov_deg) -> tuple[np.ndarray, np.ndarray]:
    """Column azimuths and row elevations (deg, scanner frame) of a scan.

    Azimuths ``j * step`` for ``j`` in ``0 .. round(360 / step) - 1``; elevations
    ``lo + (i + 0.5) * step`` for ``i`` in ``0 .. round((hi - lo) / step) - 1``.
    """
    step = _check_step(angular_step_deg)
    lo, hi = _check_fov(vertical_fov_deg)
    n_cols = max(1, round(360.0 / step))
    n_rows = max(1, round((hi - lo) / step))
    az = np.arange(n_cols) * (360.0 / n_cols)
    el = lo + (np.arange(n_rows) + 0.5) * ((hi - lo) / n_rows)
    return az, el


def _scanner_pose(scene: Scene, s: ScanSettings) -> tuple[np.ndarray, float]:
    x, y = s.station_xy_m
    origin = np.array([x, y, float(terrain_height(scene, x, y)) + s.scanner_height_m])
    heading_deg = s.heading_deg
    if heading_deg is None:
        rng = np.random.default_rng(np.random.SeedSequence([int(s.seed), 0x4EAD]))
        heading_deg = float(rng.random() * 360.0)
    return origin, float(heading_deg)


def _table_pose(
    s: ScanSettings, origin: np.ndarray, heading_deg: float
) -> tuple[np.ndarray, float]:
    """Where the truth tables are measured from: the station (``frame: scanner``) or the
    plot centre, scene axes (``frame: plot``; the truth, without registration error)."""
    if s.frame == "plot":
        return np.zeros(3), 0.0
    return origin, heading_deg


#: Free space (m) a station needs around the tripod, beyond the radius of what stands there.
_STATION_CLEARANCE_M = 0.5


def _check_station_clear(scene: Scene, station_xy: tuple[float, float]) -> None:
    """ConfigError when the station stands inside or next to a stem, pole or shrub."""
    xy = np.asarray(station_xy, dtype=np.float64)
    for what, centres, radius in (
        ("the stem of tree", scene.tree_xy, scene.tree_dbh_m / 2),
        ("pole", scene.pole_xy, scene.pole_radius_m),
        ("shrub", scene.shrub_xyz[:, :2], scene.shrub_radius_m),
    ):
        if not len(centres):
            continue
        gap = np.hypot(*(centres - xy).T) - radius
        i = int(np.argmin(gap))
        if gap[i] < _STATION_CLEARANCE_M:
            number = int(scene.tree_id[i]) if what.endswith("tree") else i
            raise ConfigError(
                f"synthetic setting station_xy_m={xy.tolist()!r}: the station stands "
                f"{max(gap[i], 0.0):.2f} m from {what} {number} (at "
                f"{np.round(centres[i], 2).tolist()}); a tripod needs "
                f"{_STATION_CLEARANCE_M} m of free ground: move the station"
            )


@dataclass(frozen=True, eq=False)
class _Station:
    """One scan set up: the scene seen from the scanner, and the scan's rays."""

    settings: ScanSettings
    scene: Scene
    packed: PackedScene
    cull: CullTable
    origin: np.ndarray
    heading_deg: float
    az_deg: np.ndarray
    el_deg: np.ndarray
    registration: Registration

    @classmethod
    def set_up(cls, s: ScanSettings) -> _Station:
        az_deg, el_deg = scan_geometry(s.angular_step_deg, s.vertical_fov_deg)
        scene = make_scene(s.seed, s.scene)
        _check_station_clear(scene, s.station_xy_m)
        origin, heading = _scanner_pose(scene, s)
        packed = pack_scene(scene)
        sigmas = (s.registration_sigma_m, s.registration_sigma_deg)
        reg = register_station(s.frame, s.seed, origin, heading, sigmas)
        cull = cull_table(packed, origin)
        return cls(s, scene, packed, cull, origin, heading, az_deg, el_deg, reg)

    def shots(self) -> tuple[ShotImages | None, dict]:
        """The scanner camera's images (``None`` without a camera) and their summary."""
        cam = self.settings.camera
        summary: dict = {"camera_shots": cam.shots}
        if not cam.shots:
            return None, summary
        images, figures = take_shots(
            cam, self.scene, self.packed, seed=self.settings.seed,
            vertical_fov_deg=self.settings.vertical_fov_deg,
            angular_step_deg=self.settings.angular_step_deg, heading_deg=self.heading_deg,
            origin=self.origin,
        )  # fmt: skip
        return images, {**summary, **figures}

    def cast(self, c0: int, c1: int, images: ShotImages | None) -> dict[str, np.ndarray]:
        """The points of columns ``c0 .. c1 - 1`` (:data:`SCAN_FIELDS`), in scan order."""
        s, az_deg, el_deg = self.settings, self.az_deg, self.el_deg
        heading, origin = self.heading_deg, self.origin
        el = np.radians(el_deg)
        rays = raycast.ColumnRays(
            az=np.ascontiguousarray(np.radians(az_deg[c0:c1] + heading)),
            index=np.arange(c0, c1, dtype=np.int64),
            el=el, origin=origin, t_max=s.max_range_m, noise_sd=s.range_noise_m,
        )  # fmt: skip
        hits = raycast.scan_columns(rays, self.packed, self.cull)
        jj, ii = np.nonzero(hits.t > 0)  # row-major: column by column, bottom to top
        t = hits.t[jj, ii]
        az_s = np.radians(az_deg[c0:c1])
        cos_a, sin_a = np.cos(az_s)[jj], np.sin(az_s)[jj]
        ce, se = np.cos(el), np.sin(el)
        x = t * ce[ii] * cos_a
        y = t * ce[ii] * sin_a
        z = t * se[ii]
        if images is not None:
            # The point in the scene frame, coloured from the camera's shots.
            ch, sh = np.cos(np.radians(heading)), np.sin(np.radians(heading))
            pts = np.column_stack(
                [origin[0] + ch * x - sh * y, origin[1] + sh * x + ch * y, origin[2] + z]
            )
            rgb = images.colour(pts, az_deg[c0 + jj], el_deg[ii]) / 255.0
        else:
            rgb = np.clip(hits.rgb[jj, ii] / 255.0, 0.0, 1.0)
        rgb16 = np.rint(rgb * 65535.0).astype(np.uint16)
        return {
            "x": x,
            "y": y,
            "z": z,
            "intensity": np.rint(np.clip(hits.refl[jj, ii], 0, 1) * 65535).astype(np.uint16),
            "red": rgb16[:, 0],
            "green": rgb16[:, 1],
            "blue": rgb16[:, 2],
            "classification": hits.cls[jj, ii],
            "gps_time": (c0 + jj) * _COLUMN_PERIOD_S + ii * (_COLUMN_PERIOD_S / el_deg.size),
            "gt_label": hits.gt[jj, ii],
            "tree_id": hits.tid[jj, ii],
        }

    def summary(self, camera: dict) -> dict:
        scene, n_cols, n_rows = self.scene, self.az_deg.size, self.el_deg.size
        near = tree_table(scene, self.origin, self.heading_deg)["distance_m"] <= 15.0
        return {
            "n_rays": int(n_cols * n_rows),
            "n_columns": int(n_cols),
            "n_rows": int(n_rows),
            "n_trees": scene.n_trees,
            "n_trees_within_15m": int(np.sum(near)),
            "n_shrubs": int(scene.shrub_xyz.shape[0]),
            "n_poles": int(scene.pole_xy.shape[0]),
            "n_logs": int(scene.log_xyz.shape[0]),
            "heading_deg": self.heading_deg,
            "scanner_origin_scene": self.origin.tolist(),
            "outer_radius_m": float(scene.outer_radius_m),
            "pose": self.registration.as_dict(),
            **camera,
        }


def _iter_scan(s: ScanSettings, *, threads: int, chunk_rays: int) -> Iterator[dict]:
    """Yield the scan as dicts of arrays, chunk of columns by chunk, plus a final summary."""
    station = _Station.set_up(s)
    n_cols, n_rows = station.az_deg.size, station.el_deg.size
    cols_per_chunk = max(1, int(chunk_rays) // n_rows)
    stem_counts = np.zeros(station.scene.n_trees + 1, dtype=np.int64)
    with raycast.numba_threads(threads):
        images, camera_summary = station.shots()
        for c0 in range(0, n_cols, cols_per_chunk):
            part = station.cast(c0, min(n_cols, c0 + cols_per_chunk), images)
            station.registration.apply(part)
            stem = part["gt_label"] == 1
            stem_counts += np.bincount(part["tree_id"][stem], minlength=stem_counts.size)
            yield part
    trees = tree_table(station.scene, *_table_pose(s, station.origin, station.heading_deg))
    trees["n_stem_points"] = stem_counts[1:]
    yield {"_summary": station.summary(camera_summary), "_trees": trees}


def scan_synthetic(
    settings: ScanSettings | None = None,
    /,
    *,
    threads: int = 1,
    chunk_rays: int = _RAYS_PER_CHUNK,
    **keywords,
) -> dict[str, np.ndarray]:
    """Scan a procedural forest plot in memory.

    Parameters
    ----------
    settings
        The scan's settings (:class:`ScanSettings`), or none and the settings as
        keywords: ``seed`` and any of :data:`SCAN_DEFAULTS` (see
        :func:`write_synthetic_scan`).
    threads
        Numba threads (results do not depend on it).
    chunk_rays
        Rays cast per block of columns (results do not depend on it).

    Returns
    -------
    dict of numpy arrays
        One entry per point, in scan order: ``x, y, z`` float64 (m, the scan's
        ``frame``, not quantised), ``intensity, red, green, blue`` uint16, ``classification, gt_label``
        uint8, ``tree_id`` int32, ``gps_time`` float64 (s). The key ``summary`` holds
        a dict like the one :func:`write_synthetic_scan` returns, ``trees`` the tree
        table (:func:`tree_table`, with ``n_stem_points``).

    Notes
    -----
    Memory: about 45 bytes per returned point plus about 40 bytes per ray of one chunk
    and the camera's 8-bit images. Use :func:`write_synthetic_scan` for fine steps
    (0.04 deg gives ~20 M points).
    """
    t0 = time.perf_counter()
    s = _settings(settings, keywords)
    chunks: list[dict] = []
    summary: dict = {}
    trees: dict = {}
    for part in _iter_scan(s, threads=threads, chunk_rays=chunk_rays):
        if "_summary" in part:
            summary, trees = part["_summary"], part["_trees"]
        else:
            chunks.append(part)
    out = {
        k: np.concatenate([c[k] for c in chunks] or [np.zeros(0)]).astype(dt)
        for k, dt in SCAN_FIELDS.items()
    }
    summary["n_points"] = int(out["x"].size)
    summary["seconds"] = time.perf_counter() - t0
    out["summary"] = summary  # type: ignore[assignment]
    out["trees"] = trees  # type: ignore[assignment]
    return out


def tree_table(scene: Scene, origin: np.ndarray, heading_deg: float) -> dict[str, np.ndarray]:
    """Per-tree truth measured from ``origin`` with x at scene azimuth ``heading_deg`` (the
    scanner frame; origin 0 and heading 0 give the plot frame); columns of
    ``{scan}.trees.csv``.

    Returns
    -------
    dict of numpy arrays, one entry per tree
        ``tree_id`` int32 (as in the LAZ); ``base_x, base_y, base_z`` (stem axis where it
        meets the terrain); ``x, y, z`` (stem axis at breast height, 1.3 m above that
        point); ``dbh_m`` (diameter at breast height); ``height_m`` (from the base to the
        top, along the axis); ``lean_deg``, ``lean_azimuth_deg`` (the same frame, from +x
        counter-clockwise); ``species`` (str, one of :data:`cubeseg.synthetic.SPECIES`);
        ``crown_base_m`` (height of the crown base above the base point);
        ``distance_m`` (horizontal distance of the breast-height point to ``origin``: the
        scanner, or the plot centre);
        ``in_plot`` (bool: the stem base lies within ``plot_radius_m`` of the plot centre).
    """
    h = np.radians(heading_deg)
    rot = np.array([[np.cos(h), np.sin(h)], [-np.sin(h), np.cos(h)]])  # scene -> scanner
    T = scene.n_trees
    ground = scene.tree_ground_xyz() if T else np.zeros((0, 3))
    bh = scene.tree_breast_height_xyz() if T else np.zeros((0, 3))
    gxy = (ground[:, :2] - origin[:2]) @ rot.T
    bxy = (bh[:, :2] - origin[:2]) @ rot.T
    axis = scene.tree_axis() if T else np.zeros((0, 3))
    s_ground = (ground[:, 2] - scene.tree_base_z) / np.maximum(axis[:, 2], 1e-9)
    return {
        "tree_id": scene.tree_id,
        "base_x": gxy[:, 0],
        "base_y": gxy[:, 1],
        "base_z": ground[:, 2] - origin[2],
        "x": bxy[:, 0],
        "y": bxy[:, 1],
        "z": bh[:, 2] - origin[2],
        "dbh_m": scene.tree_dbh_m.copy(),
        "height_m": (scene.tree_height_m - s_ground) * axis[:, 2],
        "lean_deg": scene.tree_lean_deg.copy(),
        "lean_azimuth_deg": (scene.tree_lean_azimuth_deg - heading_deg) % 360.0,
        "species": np.array([SPECIES[i] for i in scene.tree_species], dtype=str),
        "crown_base_m": (scene.tree_crown_base_m - s_ground) * axis[:, 2],
        "distance_m": np.hypot(bxy[:, 0], bxy[:, 1]),
        "in_plot": np.hypot(scene.tree_xy[:, 0], scene.tree_xy[:, 1]) <= scene.plot_radius_m,
    }


#: Columns of ``{scan}.trees.csv``, in order, with the decimals written.
TREE_CSV_COLUMNS: dict[str, int | None] = {
    "tree_id": None,
    "base_x": 4,
    "base_y": 4,
    "base_z": 4,
    "x": 4,
    "y": 4,
    "z": 4,
    "dbh_m": 5,
    "height_m": 3,
    "lean_deg": 3,
    "lean_azimuth_deg": 2,
    "species": None,
    "crown_base_m": 3,
    "distance_m": 4,
    "in_plot": None,
    "n_stem_points": None,
}


def write_tree_table(path: str | os.PathLike[str], trees: dict[str, np.ndarray]) -> None:
    """Write the tree table as CSV (atomically; columns :data:`TREE_CSV_COLUMNS`)."""
    with atomic_output(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(TREE_CSV_COLUMNS)
        n = trees["tree_id"].size
        cols = []
        for name, decimals in TREE_CSV_COLUMNS.items():
            v = trees[name]
            if name == "in_plot":
                cols.append([int(b) for b in v])
            elif decimals is None:
                cols.append(v.tolist())
            else:
                cols.append(np.round(v.astype(np.float64), decimals).tolist())
        for i in range(n):
            w.writerow([c[i] for c in cols])


def scan_ground_truth(settings: ScanSettings | None = None, /, **keywords) -> dict[str, np.ndarray]:
    """Trees and poles of a synthetic scan, in the scan's ``frame`` (scanner-centred, or
    the plot's without registration error).

    Takes the same settings as :func:`write_synthetic_scan` (scanner-only settings such
    as ``angular_step_deg`` do not change the result).

    Returns
    -------
    dict of numpy arrays
        The tree table of :func:`tree_table` (without ``n_stem_points``, which needs the
        scan), plus the poles: ``pole_x``, ``pole_y`` (m), ``pole_radius_m``.
    """
    s = _settings(settings, keywords)
    scene = make_scene(s.seed, s.scene)
    origin, heading = _table_pose(s, *_scanner_pose(scene, s))
    h = np.radians(heading)
    rot = np.array([[np.cos(h), np.sin(h)], [-np.sin(h), np.cos(h)]])  # scene -> scanner
    out = tree_table(scene, origin, heading)
    pxy = (scene.pole_xy - origin[:2]) @ rot.T
    out.update(pole_x=pxy[:, 0], pole_y=pxy[:, 1], pole_radius_m=scene.pole_radius_m.copy())
    return out


def _las_header(seed: int) -> laspy.LasHeader:
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.array([0.0, 0.0, 0.0])
    header.add_extra_dims(
        [
            laspy.ExtraBytesParams(
                name="gt_label", type=np.uint8, description="1 stem, 0 other (ground truth)"
            ),
            laspy.ExtraBytesParams(
                name="tree_id", type=np.int32, description="tree number >= 1, 0 not a tree"
            ),
        ]
    )
    header.system_identifier = "cubeseg synthetic TLS"
    header.generating_software = f"cubeseg synthetic seed={int(seed)}"[:32]
    return header


def _write_points(writer: laspy.LasWriter, header: laspy.LasHeader, part: dict) -> None:
    n = part["x"].size
    rec = laspy.ScaleAwarePointRecord.zeros(n, header=header)
    for name in SCAN_FIELDS:
        setattr(rec, name, part[name])
    rec.return_number = np.ones(n, dtype=np.uint8)
    rec.number_of_returns = np.ones(n, dtype=np.uint8)
    writer.write_points(rec)


def _stream_laz(path: os.PathLike[str], s: ScanSettings, *, threads: int, chunk_rays: int) -> dict:
    """Scan and append the points to a new LAZ at ``path``; return the scan's summary (with
    ``n_points``, ``n_stem_points`` and, under ``_trees``, the tree table)."""
    header = _las_header(s.seed)
    summary: dict = {}
    n_points = n_stem = 0
    with laspy.open(path, mode="w", header=header, laz_backend=laspy.LazBackend.Lazrs) as writer:
        for part in _iter_scan(s, threads=threads, chunk_rays=chunk_rays):
            if "_summary" in part:
                summary = {**part["_summary"], "_trees": part["_trees"]}
            elif part["x"].size:
                _write_points(writer, header, part)
                n_points += part["x"].size
                n_stem += int(np.count_nonzero(part["gt_label"]))
    return {**summary, "n_points": n_points, "n_stem_points": n_stem}


def write_synthetic_scan(
    out_path: str | os.PathLike[str],
    settings: ScanSettings | None = None,
    /,
    *,
    trees_path: str | os.PathLike[str] | None = None,
    pose_path: str | os.PathLike[str] | None = None,
    threads: int = 1,
    chunk_rays: int = _RAYS_PER_CHUNK,
    **keywords,
) -> dict:
    """Scan a procedural forest plot and write it as a LAZ file (and its tree table).

    Parameters
    ----------
    out_path
        Output ``.laz`` path (written atomically).
    settings
        The scan's settings (:class:`ScanSettings`, e.g.
        ``ScanSettings.from_config(config_entry)``), or none and the same settings as
        keywords: ``seed`` (same seed and settings -> identical points) and any of
        :data:`SCAN_DEFAULTS` (the config schema's ``synthetic_scan``, described in
        ``docs/synthetic.md``).
    trees_path
        Where to write the per-tree truth as CSV (:data:`TREE_CSV_COLUMNS`); ``None``
        writes none.
    pose_path
        Where to write the station's pose as JSON
        (:func:`cubeseg.io.pose.write_station_pose`; the summary's ``pose``); ``None``
        writes none.
    threads
        Numba threads (results do not depend on it).
    chunk_rays
        Rays per block of columns cast and appended at once (bounds memory).

    Returns
    -------
    dict
        ``path, trees_path, pose_path, n_points, n_rays, n_columns, n_rows, n_trees,
        n_trees_within_15m, n_shrubs, n_poles, n_logs, n_stem_points, heading_deg,
        scanner_origin_scene, outer_radius_m, pose, camera_*, seconds``.

    Notes
    -----
    LAS 1.4 point format 7, scale 0.001 m, offsets 0, coordinates relative to the
    scanner (x along the scanner's azimuth 0, z up) or, with ``frame: plot``, in the
    plot's frame with the registration error (``pose``), extra dims ``gt_label`` uint8 and
    ``tree_id`` int32; classes 2 ground, 3 shrubs/logs, 5 stems/crowns, 64 poles; RGB
    16-bit. Memory stays bounded: about 40 bytes per ray of one chunk (1.5 M rays by
    default, ~60 MB), the camera's 8-bit images (about 3 bytes per ray) plus laspy's and
    lazrs's buffers, whatever the angular step.
    """
    t0 = time.perf_counter()
    s = _settings(settings, keywords)
    with atomic_output(out_path) as tmp:
        summary = _stream_laz(tmp, s, threads=threads, chunk_rays=chunk_rays)
        trees = summary.pop("_trees")
        if trees_path is not None:
            write_tree_table(trees_path, trees)
        if pose_path is not None:
            write_station_pose(pose_path, summary["pose"])
    summary.update(
        path=str(out_path),
        trees_path=None if trees_path is None else str(trees_path),
        pose_path=None if pose_path is None else str(pose_path),
        seconds=time.perf_counter() - t0,
        angular_step_deg=s.angular_step_deg,
        seed=s.seed,
    )
    log.info(
        "synthetic scan %s: %d points from %d rays, %d trees (%d within 15 m), %.1f s",
        out_path,
        summary["n_points"],
        summary["n_rays"],
        summary["n_trees"],
        summary["n_trees_within_15m"],
        summary["seconds"],
    )
    return summary
