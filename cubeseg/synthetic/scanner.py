"""A simulated single-station tripod TLS (RIEGL VZ-400-like) scanning a procedural forest.

The scanner stands ``scanner_height_m`` above the terrain at the plot centre, turns
through 360 deg in azimuth in columns ``angular_step_deg`` apart and, per column, fires
rays from the lowest to the highest elevation of ``vertical_fov_deg`` in the same step.
Only rays that hit something within ``max_range_m`` give a point (no sky points).
Ranges get Gaussian noise of ``range_noise_m``. Points are written in scan order (column
by column, bottom to top) with increasing ``gps_time``.
"""

from __future__ import annotations

import csv
import logging
import os
import time
from collections.abc import Iterator

import laspy
import numba
import numpy as np

from cubeseg.errors import ConfigError
from cubeseg.io.files import atomic_output
from cubeseg.synthetic import raycast
from cubeseg.synthetic.packing import cull_table, pack_scene
from cubeseg.synthetic.scene import Scene, make_scene, terrain_height
from cubeseg.synthetic.tlscamera import (
    CAMERA_DEFAULTS,
    ScannerCamera,
    colour_points,
    plan_shots,
    render_shots,
    shot_index,
    shot_tables,
)

__all__ = [
    "SCAN_DEFAULTS",
    "SCAN_FIELDS",
    "SCENE_DEFAULTS",
    "TREE_CSV_COLUMNS",
    "scan_geometry",
    "scan_settings",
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

#: Scene settings (passed to :func:`cubeseg.synthetic.make_scene`) and their defaults.
SCENE_DEFAULTS: dict[str, object] = {
    "plot_radius_m": 40.0,
    "outer_radius_m": None,
    "tree_density_per_ha": 420.0,
    "dbh_range_cm": (10, 60),
    "height_range_m": (10, 30),
    "max_lean_deg": 4.0,
    "shrub_density_per_ha": 600.0,
    "n_poles": 3,
    "slope_deg": 5.0,
    "terrain_noise_m": 0.3,
}

#: Every setting of a synthetic scan besides ``seed`` (the config schema's
#: ``synthetic_scan``), with its default: scene, scanner and scanner camera.
SCAN_DEFAULTS: dict[str, object] = {
    "angular_step_deg": 0.1,
    **SCENE_DEFAULTS,
    "scanner_height_m": 1.5,
    "heading_deg": None,
    "vertical_fov_deg": (-40, 60),
    "range_noise_m": 0.005,
    "max_range_m": 100.0,
    **CAMERA_DEFAULTS,
}


def scan_settings(settings: dict) -> dict:
    """``settings`` completed with :data:`SCAN_DEFAULTS` (raises on an unknown key).

    ``outer_radius_m: None`` becomes ``max_range_m``: the forest reaches as far as the
    scanner sees.
    """
    unknown = sorted(set(settings) - set(SCAN_DEFAULTS))
    if unknown:
        raise ConfigError(
            f"unknown synthetic scan setting(s) {', '.join(unknown)}; known settings: "
            f"seed, {', '.join(SCAN_DEFAULTS)}"
        )
    out = dict(SCAN_DEFAULTS)
    out.update(settings)
    if out["outer_radius_m"] is None:
        out["outer_radius_m"] = max(float(out["max_range_m"]), float(out["plot_radius_m"]))
    return out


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


def _scene(seed: int, s: dict) -> Scene:
    return make_scene(seed, **{k: s[k] for k in SCENE_DEFAULTS})


def _iter_scan(seed: int, s: dict, *, threads: int, chunk_rays: int) -> Iterator[dict]:
    """Yield the scan as dicts of arrays, chunk of columns by chunk, plus a final summary.

    ``s`` holds every setting (:func:`scan_settings`).
    """
    if s["range_noise_m"] < 0:
        raise ConfigError(f"synthetic setting range_noise_m={s['range_noise_m']!r}: expected >= 0")
    if not s["max_range_m"] > 0:
        raise ConfigError(f"synthetic setting max_range_m={s['max_range_m']!r}: expected > 0")
    cam = ScannerCamera.from_settings(s)
    az_deg, el_deg = scan_geometry(s["angular_step_deg"], s["vertical_fov_deg"])
    scene = _scene(seed, s)
    origin, heading = _scanner_pose(scene, seed, s["scanner_height_m"], s["heading_deg"])
    packed = pack_scene(scene)
    cull = cull_table(packed, origin)
    n_cols, n_rows = az_deg.size, el_deg.size
    el = np.radians(el_deg)
    ce, se = np.cos(el), np.sin(el)
    row_period = _COLUMN_PERIOD_S / n_rows
    cols_per_chunk = max(1, int(chunk_rays) // n_rows)
    stem_counts = np.zeros(scene.n_trees + 1, dtype=np.int64)
    old_threads = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS)))
    camera_summary: dict = {"camera_shots": cam.shots}
    try:
        if cam.shots:
            t_cam = time.perf_counter()
            shots, response = plan_shots(
                cam,
                seed=seed,
                vertical_fov_deg=s["vertical_fov_deg"],
                angular_step_deg=s["angular_step_deg"],
                heading_deg=heading,
                origin=origin,
            )
            pixels, offsets = render_shots(scene, packed, shots, response, cam)
            tables = shot_tables(shots)
            camera_summary.update(
                camera_images=len(shots),
                camera_image_size=[shots[0].width, shots[0].height],
                camera_gamma=response["gamma"],
                camera_saturation=response["saturation"],
                camera_seconds=time.perf_counter() - t_cam,
            )
        for c0 in range(0, n_cols, cols_per_chunk):
            c1 = min(n_cols, c0 + cols_per_chunk)
            col_index = np.arange(c0, c1, dtype=np.int64)
            az_s = np.radians(az_deg[c0:c1])
            col_az = np.ascontiguousarray(np.radians(az_deg[c0:c1] + heading))
            rays = raycast.ColumnRays(
                col_az, col_index, el, origin, float(s["max_range_m"]), float(s["range_noise_m"])
            )
            hits = raycast.scan_columns(rays, packed, cull)
            out_t, out_rgb, out_refl, out_cls, out_gt, out_tid = hits.arrays()
            hit = out_t > 0
            jj, ii = np.nonzero(hit)  # row-major: column by column, bottom to top
            t = out_t[jj, ii]
            cos_a, sin_a = np.cos(az_s)[jj], np.sin(az_s)[jj]
            x = t * ce[ii] * cos_a
            y = t * ce[ii] * sin_a
            z = t * se[ii]
            if cam.shots:
                # The point in the scene frame, coloured from the camera's shots.
                ch, sh = np.cos(np.radians(heading)), np.sin(np.radians(heading))
                pts = np.column_stack(
                    [origin[0] + ch * x - sh * y, origin[1] + sh * x + ch * y, origin[2] + z]
                )
                k = shot_index(cam, s["vertical_fov_deg"], az_deg[c0 + jj], el_deg[ii])
                rgb = colour_points(pts, k, tables, pixels, offsets) / 255.0
            else:
                rgb = np.clip(out_rgb[jj, ii] / 255.0, 0.0, 1.0)
            rgb16 = np.rint(rgb * 65535.0).astype(np.uint16)
            gt = out_gt[jj, ii]
            tid = out_tid[jj, ii]
            stem_counts += np.bincount(tid[gt == 1], minlength=stem_counts.size)
            yield {
                "x": x,
                "y": y,
                "z": z,
                "intensity": np.rint(np.clip(out_refl[jj, ii], 0, 1) * 65535).astype(np.uint16),
                "red": rgb16[:, 0],
                "green": rgb16[:, 1],
                "blue": rgb16[:, 2],
                "classification": out_cls[jj, ii],
                "gps_time": (c0 + jj) * _COLUMN_PERIOD_S + ii * row_period,
                "gt_label": gt,
                "tree_id": tid,
            }
    finally:
        numba.set_num_threads(old_threads)
    trees = tree_table(scene, origin, heading)
    trees["n_stem_points"] = stem_counts[1:]
    yield {
        "_summary": {
            "n_rays": int(n_cols * n_rows),
            "n_columns": int(n_cols),
            "n_rows": int(n_rows),
            "n_trees": scene.n_trees,
            "n_trees_within_15m": int(np.sum(trees["distance_m"] <= 15.0)),
            "n_shrubs": int(scene.shrub_xyz.shape[0]),
            "n_poles": int(scene.pole_xy.shape[0]),
            "n_logs": int(scene.log_xyz.shape[0]),
            "heading_deg": heading,
            "scanner_origin_scene": origin.tolist(),
            "outer_radius_m": float(scene.outer_radius_m),
            **camera_summary,
        },
        "_trees": trees,
    }


def scan_synthetic(
    *, seed: int, threads: int = 1, chunk_rays: int = _RAYS_PER_CHUNK, **settings
) -> dict[str, np.ndarray]:
    """Scan a procedural forest plot in memory.

    Parameters
    ----------
    seed
        Scene, scanner and camera seed.
    threads
        Numba threads (results do not depend on it).
    chunk_rays
        Rays cast per block of columns (results do not depend on it).
    **settings
        Any of :data:`SCAN_DEFAULTS` (see :func:`write_synthetic_scan`).

    Returns
    -------
    dict of numpy arrays
        One entry per point, in scan order: ``x, y, z`` float64 (m, scanner frame, not
        quantised), ``intensity, red, green, blue`` uint16, ``classification, gt_label``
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
    chunks: list[dict] = []
    summary: dict = {}
    trees: dict = {}
    for part in _iter_scan(seed, scan_settings(settings), threads=threads, chunk_rays=chunk_rays):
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
    """Per-tree truth in the scan's (scanner-centred) frame; columns of ``{scan}.trees.csv``.

    Returns
    -------
    dict of numpy arrays, one entry per tree
        ``tree_id`` int32 (as in the LAZ); ``base_x, base_y, base_z`` (stem axis where it
        meets the terrain); ``x, y, z`` (stem axis at breast height, 1.3 m above that
        point); ``dbh_m`` (diameter at breast height); ``height_m`` (from the base to the
        top, along the axis); ``lean_deg``, ``lean_azimuth_deg`` (scanner frame, from +x
        counter-clockwise); ``species`` (str, one of :data:`cubeseg.synthetic.SPECIES`);
        ``crown_base_m`` (height of the crown base above the base point);
        ``distance_m`` (horizontal distance of the breast-height point to the scanner);
        ``in_plot`` (bool: the stem base lies within ``plot_radius_m`` of the plot centre).
    """
    from cubeseg.synthetic.scene import SPECIES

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


def scan_ground_truth(*, seed: int, **settings) -> dict[str, np.ndarray]:
    """Trees and poles of a synthetic scan, in the scan's (scanner-centred) frame.

    Takes the same keyword settings as :func:`write_synthetic_scan` (scanner-only
    settings such as ``angular_step_deg`` do not change the result).

    Returns
    -------
    dict of numpy arrays
        The tree table of :func:`tree_table` (without ``n_stem_points``, which needs the
        scan), plus the poles: ``pole_x``, ``pole_y`` (m), ``pole_radius_m``.
    """
    s = scan_settings(settings)
    scene = _scene(seed, s)
    origin, heading = _scanner_pose(scene, seed, s["scanner_height_m"], s["heading_deg"])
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


def write_synthetic_scan(
    out_path: str | os.PathLike[str],
    *,
    seed: int,
    trees_path: str | os.PathLike[str] | None = None,
    threads: int = 1,
    chunk_rays: int = _RAYS_PER_CHUNK,
    **settings,
) -> dict:
    """Scan a procedural forest plot and write it as a LAZ file (and its tree table).

    Parameters
    ----------
    out_path
        Output ``.laz`` path (written atomically).
    seed
        Scene, scanner and camera seed (same seed and settings -> identical points).
    trees_path
        Where to write the per-tree truth as CSV (:data:`TREE_CSV_COLUMNS`); ``None``
        writes none.
    threads
        Numba threads (results do not depend on it).
    chunk_rays
        Rays per block of columns cast and appended at once (bounds memory).
    **settings
        Any of :data:`SCAN_DEFAULTS`, as in the config schema ``synthetic_scan`` and
        ``docs/synthetic.md``: ``angular_step_deg`` (horizontal and vertical step, the
        paper's scans use 0.04); the scene (``plot_radius_m``, ``outer_radius_m``, tree,
        shrub, pole and terrain settings, see :func:`cubeseg.synthetic.make_scene`); the
        scanner (``scanner_height_m``, ``heading_deg``: scene-frame azimuth of the
        scanner's x axis, ``None`` draws it from the seed; ``vertical_fov_deg``,
        ``range_noise_m``, ``max_range_m``: rays with no hit closer give no point); the
        scanner's camera (``camera_*``, see :mod:`cubeseg.synthetic.tlscamera`).

    Returns
    -------
    dict
        ``path, trees_path, n_points, n_rays, n_columns, n_rows, n_trees,
        n_trees_within_15m, n_shrubs, n_poles, n_logs, n_stem_points, heading_deg,
        scanner_origin_scene, outer_radius_m, camera_*, seconds``.

    Notes
    -----
    LAS 1.4 point format 7, scale 0.001 m, offsets 0, coordinates relative to the
    scanner (x along the scanner's azimuth 0, z up), extra dims ``gt_label`` uint8 and
    ``tree_id`` int32; classes 2 ground, 3 shrubs/logs, 5 stems/crowns, 64 poles; RGB
    16-bit. Memory stays bounded: about 40 bytes per ray of one chunk (1.5 M rays by
    default, ~60 MB), the camera's 8-bit images (about 3 bytes per ray) plus laspy's and
    lazrs's buffers, whatever the angular step.
    """
    t0 = time.perf_counter()
    s = scan_settings(settings)
    header = _las_header(seed)
    summary: dict = {}
    trees: dict = {}
    n_points = 0
    n_stem = 0
    with atomic_output(out_path) as tmp:
        with laspy.open(tmp, mode="w", header=header, laz_backend=laspy.LazBackend.Lazrs) as writer:
            for part in _iter_scan(seed, s, threads=threads, chunk_rays=chunk_rays):
                if "_summary" in part:
                    summary, trees = part["_summary"], part["_trees"]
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
        if trees_path is not None:
            write_tree_table(trees_path, trees)
    summary.update(
        path=str(out_path),
        trees_path=None if trees_path is None else str(trees_path),
        n_points=n_points,
        n_stem_points=n_stem,
        seconds=time.perf_counter() - t0,
        angular_step_deg=float(s["angular_step_deg"]),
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
