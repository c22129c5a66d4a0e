"""Virtual stations of a merged cloud: viewpoints inside the plot, chosen from the cloud.

A plot handed over as one merged cloud (registered scans concatenated, their scanner
positions lost: what 3DFin and FSCT take) is mostly hidden behind itself from any single
origin. cubeseg labels it through *virtual stations*: each viewpoint is projected,
segmented and reprojected as a scan of the merged file with that origin, and
:func:`cubeseg.projection.merged.label_merged` fuses them (docs/plots.md, "Merged clouds
through virtual stations").

:func:`choose_viewpoints` places them where a tripod could stand and from where the cloud is
seen:

1. a grid of ``cell_m`` cells over the cloud's x, y; each cell's ground is a low percentile
   of its points' z, replaced by its neighbours' median where it stands more than 0.5 m
   above it (a cell whose floor no scan saw);
2. a cell is a *candidate* when its ground was seen, it and each of its 8 neighbours hold
   at least ``min_cover`` times the median occupied cell's points (not the sparse edge of
   the cloud, nor next to it), and no point stands between ``band_m`` above the ground
   within ``clearance_m`` of its centre (not in a stem, a shrub or a branch);
3. the ``n`` viewpoints are spread by a k-means of the occupied cells (each weighted by its
   points), started by farthest-point sampling from the candidate nearest the cloud's
   centre, each centre snapped to the nearest candidate not yet taken after every step:
   each viewpoint ends at the middle of the part of the cloud nearest to it, where it sees
   most of that part at short range.

Each viewpoint stands at its cell's centre, ``height_m`` above its ground.
:func:`write_viewpoints` chooses them for a merged LAZ and writes one station pose file per
viewpoint (:func:`cubeseg.io.pose.write_station_pose`), which the spherical step reads as
a synthetic station's.
"""

from __future__ import annotations

import logging
import math
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cubeseg.errors import ConfigError, ViewpointError

__all__ = ["choose_viewpoints", "viewpoint_pose", "write_viewpoints"]

logger = logging.getLogger(__name__)

#: A cell's ground: this quantile of its points' z.
_GROUND_QUANTILE = 0.05
#: A cell whose ground stands more than this above its neighbours' median (m) saw no floor.
_GROUND_STEP_M = 0.5
#: The grid may hold at most this many cells (its arrays take about 100 bytes per cell).
_MAX_CELLS = 20_000_000
#: Lloyd iterations of the spreading k-means, at most.
_ITERATIONS = 30
#: The most viewpoints: a viewpoint's index is a uint8 ``station`` of the labelled cloud.
MAX_VIEWPOINTS = 255


@dataclass(frozen=True)
class _Grid:
    """A grid of square cells over x, y; cells are numbered ``ix * ny + iy``."""

    x0: float
    y0: float
    cell_m: float
    nx: int
    ny: int

    @classmethod
    def cover(cls, xy: np.ndarray, cell_m: float) -> _Grid:
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        nx, ny = (int(v) + 1 for v in np.floor((hi - lo) / cell_m))
        if nx * ny > _MAX_CELLS:
            raise ViewpointError(
                f"the cloud spans {hi[0] - lo[0]:.0f} x {hi[1] - lo[1]:.0f} m: {nx * ny} cells "
                f"of cell_m={cell_m} m, more than {_MAX_CELLS}; give a larger cell_m or crop "
                "the cloud to the plot"
            )
        return cls(float(lo[0]), float(lo[1]), float(cell_m), nx, ny)

    @property
    def size(self) -> int:
        return self.nx * self.ny

    def cells(self, xy: np.ndarray) -> np.ndarray:
        ix = np.floor((xy[:, 0] - self.x0) / self.cell_m).astype(np.int64)
        iy = np.floor((xy[:, 1] - self.y0) / self.cell_m).astype(np.int64)
        np.clip(ix, 0, self.nx - 1, out=ix)
        np.clip(iy, 0, self.ny - 1, out=iy)
        return ix * self.ny + iy

    def centres(self, cells: np.ndarray) -> np.ndarray:
        ix, iy = np.divmod(np.asarray(cells, dtype=np.int64), self.ny)
        return np.column_stack(
            [self.x0 + (ix + 0.5) * self.cell_m, self.y0 + (iy + 0.5) * self.cell_m]
        )


def _windows(values: np.ndarray, grid: _Grid, fill: float) -> np.ndarray:
    """(9, cells): each cell's value and its 8 neighbours' (``fill`` beyond the grid)."""
    a = np.pad(values.reshape(grid.nx, grid.ny), 1, constant_values=fill)
    return np.stack(
        [a[1 + dx : 1 + dx + grid.nx, 1 + dy : 1 + dy + grid.ny].reshape(-1)
         for dx in (-1, 0, 1) for dy in (-1, 0, 1)]
    )  # fmt: skip


def _check_settings(
    n: int,
    height_m: float,
    cell_m: float,
    clearance_m: float,
    band_m: Sequence[float],
    min_cover: float,
    max_points: int,
) -> tuple[float, float]:
    """ConfigError naming the first bad setting; the band as (low, high)."""
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or not 1 <= n <= MAX_VIEWPOINTS:
        raise ConfigError(
            f"{n!r} viewpoints asked; expected an integer from 1 to {MAX_VIEWPOINTS} (a "
            "viewpoint's index is a uint8 station)"
        )
    for name, value, lowest in (("height_m", height_m, 0.0), ("cell_m", cell_m, 0.0)):
        if not (math.isfinite(value) and value > lowest):
            raise ConfigError(f"viewpoint setting {name}={value!r}: expected a number > 0 (m)")
    if not (math.isfinite(clearance_m) and clearance_m >= 0):
        raise ConfigError(f"viewpoint setting clearance_m={clearance_m!r}: expected >= 0 (m)")
    band = tuple(float(v) for v in band_m)
    if len(band) != 2 or not (0 <= band[0] < band[1] and math.isfinite(band[1])):
        raise ConfigError(
            f"viewpoint setting band_m={list(band_m)!r}: expected [low, high] heights above "
            "the ground (m), 0 <= low < high, e.g. [0.3, 2.5]"
        )
    if not 0 <= min_cover <= 1:
        raise ConfigError(f"viewpoint setting min_cover={min_cover!r}: expected 0..1")
    if int(max_points) < 1000:
        raise ConfigError(f"viewpoint setting max_points={max_points!r}: expected >= 1000")
    return band[0], band[1]


def _sample(xyz: np.ndarray, max_points: int) -> np.ndarray:
    """The finite points of ``xyz``, or at most ``max_points`` of them drawn with a fixed
    seed (a few are repeated; the cell statistics do not mind), in cloud order."""
    if len(xyz) > max_points:
        pick = np.sort(np.random.default_rng(0).integers(0, len(xyz), int(max_points)))
        xyz = xyz[pick]
    else:
        xyz = np.asarray(xyz, dtype=np.float64)
    return xyz[np.isfinite(xyz).all(axis=1)]


def _cell_ground(cell: np.ndarray, z: np.ndarray, grid: _Grid) -> tuple[np.ndarray, np.ndarray]:
    """Each cell's ground z (NaN where empty) and whether it saw its own floor."""
    counts = np.bincount(cell, minlength=grid.size)
    order = np.lexsort((z, cell))
    starts = np.cumsum(counts) - counts
    occupied = counts > 0
    own = np.full(grid.size, np.nan)
    at = starts[occupied] + np.floor(_GROUND_QUANTILE * (counts[occupied] - 1)).astype(np.int64)
    own[occupied] = z[order[at]]
    with warnings.catch_warnings():  # cells with no occupied neighbour: NaN, unused
        warnings.simplefilter("ignore", RuntimeWarning)
        median = np.nanmedian(_windows(own, grid, np.nan), axis=0)
    seen = occupied & (own <= median + _GROUND_STEP_M)
    ground = np.where(seen, own, median)
    return ground, seen


def _free_cells(
    sample: np.ndarray,
    cell: np.ndarray,
    ground: np.ndarray,
    centres: np.ndarray,
    band: tuple[float, float],
    clearance_m: float,
) -> np.ndarray:
    """(C,) bool: no sample point ``band`` above its ground within ``clearance_m`` of each
    centre (horizontally)."""
    from scipy.spatial import cKDTree

    h = sample[:, 2] - ground[cell]
    obstacle = (h >= band[0]) & (h <= band[1])
    if not obstacle.any() or not len(centres):
        return np.ones(len(centres), dtype=bool)
    tree = cKDTree(sample[obstacle, :2])
    d, _ = tree.query(centres, k=1, distance_upper_bound=clearance_m + 1e-9)
    return ~(d <= clearance_m)


@dataclass(frozen=True)
class _Cells:
    """The grid's statistics: occupied cells' mean x, y and points, and the candidates."""

    grid: _Grid
    ground: np.ndarray  # (cells,) ground z
    occupied: np.ndarray  # (K,) occupied cells
    xy: np.ndarray  # (K, 2) their points' mean x, y
    weight: np.ndarray  # (K,) their points
    candidates: np.ndarray  # (F,) free, covered cells with their own ground
    counts: dict[str, int]  # for the messages and the log


def _survey(
    sample: np.ndarray,
    cell_m: float,
    band: tuple[float, float],
    clearance_m: float,
    min_cover: float,
) -> _Cells:
    grid = _Grid.cover(sample[:, :2], cell_m)
    cell = grid.cells(sample[:, :2])
    counts = np.bincount(cell, minlength=grid.size).astype(np.float64)
    ground, seen = _cell_ground(cell, sample[:, 2], grid)
    occupied = np.flatnonzero(counts)
    threshold = max(min_cover * float(np.median(counts[occupied])), 1.0)
    sparsest = _windows(counts, grid, 0.0).min(axis=0)  # of each cell and its neighbours
    covered = np.flatnonzero((sparsest >= threshold) & seen)
    del sparsest
    free = _free_cells(sample, cell, ground, grid.centres(covered), band, clearance_m)
    sums = [np.bincount(cell, weights=sample[:, i], minlength=grid.size) for i in (0, 1)]
    xy = np.column_stack([s[occupied] / counts[occupied] for s in sums])
    return _Cells(
        grid=grid,
        ground=ground,
        occupied=occupied,
        xy=xy,
        weight=counts[occupied],
        candidates=covered[free],
        counts={
            "occupied": len(occupied),
            "covered": len(covered),
            "free": int(free.sum()),
            "threshold": int(math.ceil(threshold)),
        },
    )


def _farthest(points: np.ndarray, n: int, start: int) -> np.ndarray:
    """``n`` indices into ``points`` by farthest-point sampling from ``start`` (ties: the
    lowest index)."""
    chosen = [int(start)]
    d = np.hypot(*(points - points[start]).T)
    for _ in range(n - 1):
        i = int(np.argmax(d))
        chosen.append(i)
        np.minimum(d, np.hypot(*(points - points[i]).T), out=d)
    return np.array(chosen, dtype=np.int64)


def _snap(tree, targets: np.ndarray, n_candidates: int) -> np.ndarray:
    """Each target's nearest candidate not taken by an earlier target."""
    k = min(len(targets), n_candidates)
    _, near = tree.query(targets, k=k)
    near = np.asarray(near).reshape(len(targets), k)
    taken: set[int] = set()
    out = np.empty(len(targets), dtype=np.int64)
    for i, row in enumerate(near):
        out[i] = next(int(c) for c in row if int(c) not in taken)
        taken.add(int(out[i]))
    return out


def _spread(cells: _Cells, n: int) -> np.ndarray:
    """The chosen candidates (indices into ``cells.candidates``), the first the one nearest
    the cloud's weighted centre."""
    from scipy.spatial import cKDTree

    cand = cells.grid.centres(cells.candidates)
    tree = cKDTree(cand)
    w = cells.weight
    centre = (cells.xy * w[:, None]).sum(axis=0) / w.sum()
    start = int(tree.query(centre)[1])
    chosen = _farthest(cand, n, start)
    for _ in range(_ITERATIONS):
        _, owner = cKDTree(cand[chosen]).query(cells.xy)
        mass = np.bincount(owner, weights=w, minlength=n)
        target = cand[chosen].copy()
        held = mass > 0  # a centre no cell is nearest to stays where it is
        for j in (0, 1):
            target[held, j] = np.bincount(owner, weights=w * cells.xy[:, j], minlength=n)[held]
            target[held, j] /= mass[held]
        new = _snap(tree, target, len(cand))
        if np.array_equal(new, chosen):
            break
        chosen = new
    return chosen


def choose_viewpoints(
    xyz: np.ndarray,
    n: int,
    *,
    height_m: float = 1.5,
    cell_m: float = 1.0,
    clearance_m: float = 0.5,
    band_m: Sequence[float] = (0.3, 2.5),
    min_cover: float = 0.25,
    max_points: int = 4_000_000,
) -> np.ndarray:
    """``n`` virtual stations inside a merged cloud, where a tripod could stand.

    Parameters
    ----------
    xyz
        (N, 3) float64 points of the merged cloud (rows that are not finite are left out).
    n
        Viewpoints to choose, 1 to 255.
    height_m
        Height of each viewpoint above its cell's ground (m).
    cell_m
        Side of the grid's cells (m): the viewpoints stand at cell centres, one per cell.
    clearance_m
        No point may stand ``band_m`` above the ground within this horizontal distance of
        a viewpoint (m).
    band_m
        (low, high) heights above the ground where points block a cell: stems, shrubs,
        low branches; below ``low`` are the ground's own bumps and litter.
    min_cover
        A candidate cell and each of its 8 neighbours must hold at least this share of
        the median occupied cell's points.
    max_points
        The grid's statistics come from at most this many points, drawn with a fixed seed.

    Returns
    -------
    numpy.ndarray
        (n, 3) float64 viewpoints, the first the candidate nearest the cloud's weighted
        centre. The same cloud and settings give the same viewpoints.

    Raises
    ------
    ViewpointError
        No cell qualifies (the cloud too sparse, or no free ground), or fewer cells than
        ``n`` do; the message gives the counts and what to change.
    ConfigError
        A setting out of range (named).

    Notes
    -----
    Memory: the ``min(N, max_points)`` points drawn (24 bytes each, plus about 40 bytes
    each for the sort, the cells and the obstacles' tree) and about 100 bytes per grid
    cell; the cloud itself is only indexed. Time: one sort of the points drawn, one tree
    query per candidate cell and up to 30 k-means steps over the occupied cells.
    """
    band = _check_settings(n, height_m, cell_m, clearance_m, band_m, min_cover, max_points)
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz has shape {xyz.shape}; expected (N, 3)")
    sample = _sample(xyz, max_points)
    if len(sample) < 9:
        raise ViewpointError(
            f"the cloud has {len(sample)} finite points of {len(xyz)}; a viewpoint needs a "
            "covered cell of ground. Check that the file is the merged cloud."
        )
    cells = _survey(sample, float(cell_m), band, float(clearance_m), float(min_cover))
    free = len(cells.candidates)
    if free < n:
        c = cells.counts
        raise ViewpointError(
            f"{n} viewpoints asked, but the cloud ({len(xyz)} points) has {free} free, covered "
            f"cells of {cell_m} m: of its {c['occupied']} occupied cells, {c['covered']} have "
            f"their own ground and at least {c['threshold']} sampled points in each cell of "
            f"their 3 x 3 window (min_cover={min_cover} of the median cell's), and "
            f"{c['free']} of those no point {band[0]}-{band[1]} m above the ground within "
            f"clearance_m={clearance_m} m. Ask for at most {free} viewpoints, or give a "
            "smaller cell_m or clearance_m (or min_cover, for a sparse cloud)."
        )
    chosen = cells.candidates[_spread(cells, int(n))]
    xy = cells.grid.centres(chosen)
    out = np.column_stack([xy, cells.ground[chosen] + float(height_m)])
    logger.info(
        "%d viewpoints among %d free, covered cells of %g m (%d occupied)",
        n, free, cell_m, cells.counts["occupied"],
    )  # fmt: skip
    return out


def viewpoint_pose(origin: Sequence[float]) -> dict:
    """The station pose file's content of a viewpoint: the plot frame, yaw 0, no
    registration error (:func:`cubeseg.io.pose.read_station_pose` reads it)."""
    o = [float(v) for v in origin]
    return {
        "frame": "plot",
        "origin": o,
        "yaw_deg": 0.0,
        "rotation": np.eye(3).tolist(),
        "true_origin": o,
        "true_yaw_deg": 0.0,
        "translation_error_m": [0.0, 0.0, 0.0],
        "rotation_error_deg": [0.0, 0.0, 0.0],
        "registration_sigma_m": 0.0,
        "registration_sigma_deg": 0.0,
    }


def write_viewpoints(
    merged_laz: str | os.PathLike[str],
    pose_paths: Sequence[str | os.PathLike[str]],
    **settings: float,
) -> np.ndarray:
    """Choose ``len(pose_paths)`` viewpoints for a merged LAZ and write their pose files.

    ``settings`` are :func:`choose_viewpoints`' (``height_m``, ``cell_m``,
    ``clearance_m``, ``band_m``, ``min_cover``, ``max_points``). Viewpoint ``i``'s pose
    (:func:`viewpoint_pose`) goes to ``pose_paths[i]``, written atomically; the spherical
    step of the merged file as viewpoint ``i``'s scan reads its ``origin`` and ``yaw_deg``
    (``SphericalSettings.from_config(..., pose_file=...)``). Returns the (n, 3) viewpoints.

    A merged cloud that already has a dimension ``station`` (which the labelled merged
    cloud adds) is refused (FormatError). Memory: the merged cloud's x, y, z (24 bytes per
    point) and :func:`choose_viewpoints`' (0.26 GB measured for 102 M points).
    """
    from cubeseg.io.lasplot import check_merged_cloud, read_station_columns
    from cubeseg.io.pose import write_station_pose

    paths = list(pose_paths)
    if not paths:
        raise ConfigError(
            f"write_viewpoints: no pose files for {merged_laz}; expected one per viewpoint"
        )
    check_merged_cloud(merged_laz)  # refused now rather than after every viewpoint's work
    xyz = read_station_columns(merged_laz, [])["xyz"]
    viewpoints = choose_viewpoints(xyz, len(paths), **settings)  # type: ignore[arg-type]
    del xyz
    for path, origin in zip(paths, viewpoints, strict=True):
        write_station_pose(path, viewpoint_pose(origin))
    logger.info("%s: %d viewpoints written, the first at %s", merged_laz, len(paths),
                np.round(viewpoints[0], 2).tolist())  # fmt: skip
    return viewpoints
