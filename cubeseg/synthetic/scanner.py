"""A simulated single-station tripod TLS (RIEGL VZ-400-like) scanning a procedural forest.

The scanner stands ``scanner_height_m`` above the terrain at the plot centre, turns
through 360 deg in azimuth in columns ``angular_step_deg`` apart and, per column, fires
rays from the lowest to the highest elevation of ``vertical_fov_deg`` in the same step.
Only rays that hit something within ``max_range_m`` give a point (no sky points).
Ranges get Gaussian noise of ``range_noise_m``. Points are written in scan order (column
by column, bottom to top) with increasing ``gps_time``.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Iterator

import laspy
import numba
import numpy as np

from cubeseg._io import atomic_output
from cubeseg.errors import ConfigError
from cubeseg.synthetic import raycast
from cubeseg.synthetic.scene import Scene, make_scene, terrain_height

__all__ = [
    "SCAN_FIELDS",
    "scan_geometry",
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

_SCENE_KEYS = (
    "plot_radius_m",
    "tree_density_per_ha",
    "dbh_range_cm",
    "height_range_m",
    "max_lean_deg",
    "shrub_density_per_ha",
    "n_poles",
    "slope_deg",
    "terrain_noise_m",
)


def scan_geometry(angular_step_deg: float, vertical_fov_deg) -> tuple[np.ndarray, np.ndarray]:
    """Column azimuths and row elevations (deg, scanner frame) of a scan.

    Azimuths ``j * step`` for ``j`` in ``0 .. round(360 / step) - 1``; elevations
    ``lo + (i + 0.5) * step`` for ``i`` in ``0 .. round((hi - lo) / step) - 1``.
    """
    step = float(angular_step_deg)
    if not 0 < step <= 2:
        raise ConfigError(
            f"synthetic setting angular_step_deg={angular_step_deg!r}: expected 0 < step <= 2 "
            "(the paper's scans use 0.04)"
        )
    try:
        lo, hi = (float(v) for v in vertical_fov_deg)
    except (TypeError, ValueError):
        raise ConfigError(
            f"synthetic setting vertical_fov_deg={vertical_fov_deg!r}: expected [low, high] in "
            "degrees, e.g. [-40, 60]"
        ) from None
    if not -90 <= lo < hi <= 90:
        raise ConfigError(
            f"synthetic setting vertical_fov_deg={vertical_fov_deg!r}: expected "
            "-90 <= low < high <= 90"
        )
    n_cols = max(1, round(360.0 / step))
    n_rows = max(1, round((hi - lo) / step))
    az = np.arange(n_cols) * (360.0 / n_cols)
    el = lo + (np.arange(n_rows) + 0.5) * ((hi - lo) / n_rows)
    return az, el


def _scanner_pose(scene: Scene, seed: int, scanner_height_m: float, heading_deg):
    if not scanner_height_m > 0:
        raise ConfigError(f"synthetic setting scanner_height_m={scanner_height_m!r}: expected > 0")
    origin = np.array([0.0, 0.0, float(terrain_height(scene, 0.0, 0.0)) + scanner_height_m])
    if heading_deg is None:
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x4EAD]))
        heading_deg = float(rng.random() * 360.0)
    return origin, float(heading_deg)


def _iter_scan(
    seed: int,
    *,
    angular_step_deg: float,
    scanner_height_m: float,
    heading_deg,
    vertical_fov_deg,
    range_noise_m: float,
    max_range_m: float,
    threads: int,
    chunk_rays: int = _RAYS_PER_CHUNK,
    **scene_settings,
) -> Iterator[dict]:
    """Yield the scan as dicts of arrays, chunk of columns by chunk, plus a final summary."""
    if range_noise_m < 0:
        raise ConfigError(f"synthetic setting range_noise_m={range_noise_m!r}: expected >= 0")
    if not max_range_m > 0:
        raise ConfigError(f"synthetic setting max_range_m={max_range_m!r}: expected > 0")
    az_deg, el_deg = scan_geometry(angular_step_deg, vertical_fov_deg)
    scene = make_scene(seed, **scene_settings)
    origin, heading = _scanner_pose(scene, seed, scanner_height_m, heading_deg)
    packed = raycast.pack_scene(scene)
    CT, CIX, CF = raycast.cull_table(packed, origin)
    n_cols, n_rows = az_deg.size, el_deg.size
    el = np.radians(el_deg)
    ce, se = np.cos(el), np.sin(el)
    row_period = _COLUMN_PERIOD_S / n_rows
    cols_per_chunk = max(1, int(chunk_rays) // n_rows)
    old_threads = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    try:
        for c0 in range(0, n_cols, cols_per_chunk):
            c1 = min(n_cols, c0 + cols_per_chunk)
            nc = c1 - c0
            col_index = np.arange(c0, c1, dtype=np.int64)
            az_s = np.radians(az_deg[c0:c1])
            col_az = np.ascontiguousarray(np.radians(az_deg[c0:c1] + heading))
            out_t = np.empty((nc, n_rows))
            out_rgb = np.zeros((nc, n_rows, 3), dtype=np.float32)
            out_refl = np.zeros((nc, n_rows), dtype=np.float32)
            out_cls = np.zeros((nc, n_rows), dtype=np.uint8)
            out_gt = np.zeros((nc, n_rows), dtype=np.uint8)
            out_tid = np.zeros((nc, n_rows), dtype=np.int32)
            raycast.scan_columns(
                col_az, col_index, el, origin, float(max_range_m), float(range_noise_m),
                CT, CIX, CF, packed["FR"], packed["FI"], packed["VF"], packed["VI"],
                packed["TW"], packed["TP"], packed["GC"], packed["GR"], packed["SUN"],
                packed["MAT"], packed["seed"],
                out_t, out_rgb, out_refl, out_cls, out_gt, out_tid,
            )  # fmt: skip
            hit = out_t > 0
            jj, ii = np.nonzero(hit)  # row-major: column by column, bottom to top
            t = out_t[jj, ii]
            cos_a, sin_a = np.cos(az_s)[jj], np.sin(az_s)[jj]
            rgb = np.clip(out_rgb[jj, ii] / 255.0, 0.0, 1.0)
            rgb16 = np.rint(rgb * 65535.0).astype(np.uint16)
            yield {
                "x": t * ce[ii] * cos_a,
                "y": t * ce[ii] * sin_a,
                "z": t * se[ii],
                "intensity": np.rint(np.clip(out_refl[jj, ii], 0, 1) * 65535).astype(np.uint16),
                "red": rgb16[:, 0],
                "green": rgb16[:, 1],
                "blue": rgb16[:, 2],
                "classification": out_cls[jj, ii],
                "gps_time": (c0 + jj) * _COLUMN_PERIOD_S + ii * row_period,
                "gt_label": out_gt[jj, ii],
                "tree_id": out_tid[jj, ii],
            }
    finally:
        numba.set_num_threads(old_threads)
    bh = scene.tree_breast_height_xyz() if scene.n_trees else np.zeros((0, 3))
    dist = np.hypot(bh[:, 0] - origin[0], bh[:, 1] - origin[1])
    yield {
        "_summary": {
            "n_rays": int(n_cols * n_rows),
            "n_columns": int(n_cols),
            "n_rows": int(n_rows),
            "n_trees": scene.n_trees,
            "n_trees_within_15m": int(np.sum(dist <= 15.0)),
            "n_shrubs": int(scene.shrub_xyz.shape[0]),
            "n_poles": int(scene.pole_xy.shape[0]),
            "n_logs": int(scene.log_xyz.shape[0]),
            "heading_deg": heading,
            "scanner_origin_scene": origin.tolist(),
        }
    }


def scan_synthetic(
    *,
    seed: int,
    angular_step_deg: float = 0.1,
    plot_radius_m: float = 40.0,
    tree_density_per_ha: float = 420.0,
    dbh_range_cm=(10, 60),
    height_range_m=(10, 30),
    max_lean_deg: float = 4.0,
    shrub_density_per_ha: float = 600.0,
    n_poles: int = 3,
    slope_deg: float = 5.0,
    terrain_noise_m: float = 0.3,
    scanner_height_m: float = 1.5,
    heading_deg: float | None = None,
    vertical_fov_deg=(-40, 60),
    range_noise_m: float = 0.005,
    max_range_m: float = 80.0,
    threads: int = 1,
    chunk_rays: int = _RAYS_PER_CHUNK,
) -> dict[str, np.ndarray]:
    """Scan a procedural forest plot in memory.

    Parameters
    ----------
    seed, angular_step_deg, ..., max_range_m
        As in the config schema ``synthetic_scan`` (see :func:`write_synthetic_scan`).
    threads
        Numba threads (results do not depend on it).
    chunk_rays
        Rays cast per block of columns (results do not depend on it).

    Returns
    -------
    dict of numpy arrays
        One entry per point, in scan order: ``x, y, z`` float64 (m, scanner frame, not
        quantised), ``intensity, red, green, blue`` uint16, ``classification, gt_label``
        uint8, ``tree_id`` int32, ``gps_time`` float64 (s). The key ``summary`` holds
        a dict like the one :func:`write_synthetic_scan` returns.

    Notes
    -----
    Memory: about 45 bytes per returned point plus about 40 bytes per ray of one chunk.
    Use :func:`write_synthetic_scan` for fine steps (0.04 deg gives ~20 M points).
    """
    t0 = time.perf_counter()
    chunks: list[dict] = []
    summary: dict = {}
    for part in _iter_scan(
        seed,
        angular_step_deg=angular_step_deg,
        scanner_height_m=scanner_height_m,
        heading_deg=heading_deg,
        vertical_fov_deg=vertical_fov_deg,
        range_noise_m=range_noise_m,
        max_range_m=max_range_m,
        threads=threads,
        chunk_rays=chunk_rays,
        plot_radius_m=plot_radius_m,
        tree_density_per_ha=tree_density_per_ha,
        dbh_range_cm=dbh_range_cm,
        height_range_m=height_range_m,
        max_lean_deg=max_lean_deg,
        shrub_density_per_ha=shrub_density_per_ha,
        n_poles=n_poles,
        slope_deg=slope_deg,
        terrain_noise_m=terrain_noise_m,
    ):
        if "_summary" in part:
            summary = part["_summary"]
        else:
            chunks.append(part)
    out = {k: np.concatenate([c[k] for c in chunks]).astype(dt) for k, dt in SCAN_FIELDS.items()}
    summary["n_points"] = int(out["x"].size)
    summary["seconds"] = time.perf_counter() - t0
    out["summary"] = summary  # type: ignore[assignment]
    return out


def scan_ground_truth(
    *,
    seed: int,
    plot_radius_m: float = 40.0,
    tree_density_per_ha: float = 420.0,
    dbh_range_cm=(10, 60),
    height_range_m=(10, 30),
    max_lean_deg: float = 4.0,
    shrub_density_per_ha: float = 600.0,
    n_poles: int = 3,
    slope_deg: float = 5.0,
    terrain_noise_m: float = 0.3,
    scanner_height_m: float = 1.5,
    heading_deg: float | None = None,
    **_scanner_settings,
) -> dict[str, np.ndarray]:
    """Trees and poles of a synthetic scan, in the scan's (scanner-centred) frame.

    Takes the same keyword settings as :func:`write_synthetic_scan` (scanner-only
    settings such as ``angular_step_deg`` are accepted and ignored).

    Returns
    -------
    dict of numpy arrays
        Per tree: ``tree_id`` int32 (as in the LAZ), ``x, y, z`` float64 (m, stem axis
        at breast height, 1.3 m above the terrain at the stem base), ``distance_m``
        (horizontal distance to the scanner), ``dbh_m``, ``height_m``, ``lean_deg``,
        ``species`` (str, one of :data:`cubeseg.synthetic.SPECIES`). Per pole: ``pole_x``,
        ``pole_y`` (m), ``pole_radius_m``.
    """
    from cubeseg.synthetic.scene import SPECIES

    scene = make_scene(
        seed,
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
    origin, heading = _scanner_pose(scene, seed, scanner_height_m, heading_deg)
    h = np.radians(heading)
    rot = np.array([[np.cos(h), np.sin(h)], [-np.sin(h), np.cos(h)]])  # scene -> scanner

    bh = scene.tree_breast_height_xyz() if scene.n_trees else np.zeros((0, 3))
    xy = (bh[:, :2] - origin[:2]) @ rot.T
    pxy = (scene.pole_xy - origin[:2]) @ rot.T
    return {
        "tree_id": scene.tree_id,
        "x": xy[:, 0],
        "y": xy[:, 1],
        "z": bh[:, 2] - origin[2],
        "distance_m": np.hypot(xy[:, 0], xy[:, 1]),
        "dbh_m": scene.tree_dbh_m.copy(),
        "height_m": scene.tree_height_m.copy(),
        "lean_deg": scene.tree_lean_deg.copy(),
        "species": np.array([SPECIES[i] for i in scene.tree_species], dtype=str),
        "pole_x": pxy[:, 0],
        "pole_y": pxy[:, 1],
        "pole_radius_m": scene.pole_radius_m.copy(),
    }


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


def write_synthetic_scan(
    out_path: str | os.PathLike[str],
    *,
    seed: int,
    angular_step_deg: float = 0.1,
    plot_radius_m: float = 40.0,
    tree_density_per_ha: float = 420.0,
    dbh_range_cm=(10, 60),
    height_range_m=(10, 30),
    max_lean_deg: float = 4.0,
    shrub_density_per_ha: float = 600.0,
    n_poles: int = 3,
    slope_deg: float = 5.0,
    terrain_noise_m: float = 0.3,
    scanner_height_m: float = 1.5,
    heading_deg: float | None = None,
    vertical_fov_deg=(-40, 60),
    range_noise_m: float = 0.005,
    max_range_m: float = 80.0,
    threads: int = 1,
    chunk_rays: int = _RAYS_PER_CHUNK,
) -> dict:
    """Scan a procedural forest plot and write it as a LAZ file.

    Parameters
    ----------
    out_path
        Output ``.laz`` path (written atomically).
    seed
        Scene and scanner seed (same seed and settings -> identical points).
    angular_step_deg
        Horizontal and vertical step (deg); the paper's scans use 0.04.
    plot_radius_m, tree_density_per_ha, dbh_range_cm, height_range_m, max_lean_deg,
    shrub_density_per_ha, n_poles, slope_deg, terrain_noise_m
        Scene settings, see :func:`cubeseg.synthetic.make_scene`.
    scanner_height_m
        Height of the scanner above the terrain at the plot centre.
    heading_deg
        Scene-frame azimuth of the scanner's x axis; ``None`` draws it from the seed.
    vertical_fov_deg
        Lowest and highest elevation scanned (deg).
    range_noise_m
        Standard deviation of the Gaussian range noise (m).
    max_range_m
        Rays with no hit closer than this give no point.
    threads
        Numba threads (results do not depend on it).
    chunk_rays
        Rays per block of columns cast and appended at once (bounds memory).

    Returns
    -------
    dict
        ``path, n_points, n_rays, n_columns, n_rows, n_trees, n_trees_within_15m,
        n_shrubs, n_poles, n_logs, n_stem_points, heading_deg, scanner_origin_scene,
        seconds``.

    Notes
    -----
    LAS 1.4 point format 7, scale 0.001 m, offsets 0, coordinates relative to the
    scanner (x along the scanner's azimuth 0, z up), extra dims ``gt_label`` uint8 and
    ``tree_id`` int32; classes 2 ground, 3 shrubs/logs, 5 stems/crowns, 64 poles; RGB
    16-bit. Memory stays bounded: about 40 bytes per ray of one chunk (1.5 M rays by
    default, ~60 MB) plus laspy's and lazrs's buffers, whatever the angular step.
    """
    t0 = time.perf_counter()
    header = _las_header(seed)
    summary: dict = {}
    n_points = 0
    n_stem = 0
    with atomic_output(out_path) as tmp:
        with laspy.open(tmp, mode="w", header=header, laz_backend=laspy.LazBackend.Lazrs) as writer:
            for part in _iter_scan(
                seed,
                angular_step_deg=angular_step_deg,
                scanner_height_m=scanner_height_m,
                heading_deg=heading_deg,
                vertical_fov_deg=vertical_fov_deg,
                range_noise_m=range_noise_m,
                max_range_m=max_range_m,
                threads=threads,
                chunk_rays=chunk_rays,
                plot_radius_m=plot_radius_m,
                tree_density_per_ha=tree_density_per_ha,
                dbh_range_cm=dbh_range_cm,
                height_range_m=height_range_m,
                max_lean_deg=max_lean_deg,
                shrub_density_per_ha=shrub_density_per_ha,
                n_poles=n_poles,
                slope_deg=slope_deg,
                terrain_noise_m=terrain_noise_m,
            ):
                if "_summary" in part:
                    summary = part["_summary"]
                    continue
                n = part["x"].size
                if n == 0:
                    continue
                rec = laspy.ScaleAwarePointRecord.zeros(n, header=header)
                rec.x = part["x"]
                rec.y = part["y"]
                rec.z = part["z"]
                rec.intensity = part["intensity"]
                rec.red = part["red"]
                rec.green = part["green"]
                rec.blue = part["blue"]
                rec.classification = part["classification"]
                rec.gps_time = part["gps_time"]
                rec.return_number = np.ones(n, dtype=np.uint8)
                rec.number_of_returns = np.ones(n, dtype=np.uint8)
                rec.gt_label = part["gt_label"]
                rec.tree_id = part["tree_id"]
                writer.write_points(rec)
                n_points += n
                n_stem += int(np.count_nonzero(part["gt_label"]))
    summary.update(
        path=str(out_path),
        n_points=n_points,
        n_stem_points=n_stem,
        seconds=time.perf_counter() - t0,
        angular_step_deg=float(angular_step_deg),
        seed=int(seed),
    )
    log.info(
        "synthetic scan %s: %d points from %d rays, %d trees (%d within 15 m), %.1f s",
        out_path,
        n_points,
        summary["n_rays"],
        summary["n_trees"],
        summary["n_trees_within_15m"],
        summary["seconds"],
    )
    return summary
