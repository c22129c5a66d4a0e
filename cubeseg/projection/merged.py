"""A plot given as one merged cloud, labelled through virtual stations (docs/plots.md).

The merged cloud has no stations: its viewpoints are chosen from the cloud itself
(:func:`cubeseg.projection.viewpoints.choose_viewpoints`), and each one is projected,
segmented and reprojected over *all* the merged points as a scan of the merged file with
that origin (:func:`cubeseg.projection.reproject.label_scan`), so that every viewpoint's
labelled LAZ holds the same points in the same order. :func:`label_merged` then

1. **fuses** the viewpoints point by point (:class:`ViewpointSums`): a point takes the
   mean ``stem_prob`` of the viewpoints that labelled it *directly* (``n_direct > 0``:
   it won its pixel or lay within the depth tolerance of the pixel's point), and only
   where none did, the mean of the others' borrowed values (a hidden point's mean of its
   nearest directly labelled neighbours in that viewpoint); then, as for a plot's
   stations, each point takes the mean of those values in its cube of ``voxel_m``
   (:func:`cubeseg.projection.fuse.fuse_probabilities`; ``voxel_m`` 0: none);
2. gives each point a **station** for the line-of-sight tests: the nearest viewpoint
   among those that labelled it directly, else the nearest viewpoint;
3. labels the points at the threshold, without the ground (``ground.forbid_stem``), and
   runs the 3D refinement and completion with the viewpoints as stations
   (:class:`cubeseg.pointcloud.sight.Stations`), as :func:`cubeseg.projection.fuse.label_plot`
   does for a plot's real stations;
4. writes the labelled merged cloud (:func:`cubeseg.io.lasout.write_labeled_las`), every
   point and field of the merged file with the labelled LAZ's columns and ``station``.

Why a direct view outranks a borrowed one: a directly labelled point is one the network
saw, on its own pixel at its own depth; a borrowed value is a guess from the points in
front of it or beside it, right for a point inside a stem's cross-section and wrong for a
twig behind a stem. A point seen directly by one viewpoint and hidden from eight should
take the one view, not be outvoted by eight copies of its occluders' labels. Each
viewpoint counts once (not once per yaw offset): its views see the same geometry from
the same place. Measured (benchmarks/bench_viewpoints.py ``--fusion``, docs/plots.md):
with a network that is right on every pixel, so that only the geometry errs (mixed
pixels, borrowing), this rule beats the plain mean of every viewpoint's value; with a
simulated network whose errors are independent between viewpoints the plain mean wins,
because it averages more values. A real network's errors are partly shared between
viewpoints (the same bark, the same shrub), so that measurement overstates what averaging
gains; the rule is kept and the figures are in docs/plots.md. The cube mean on top raised
the stem IoU under both simulations, so it is applied as for a plot's stations.

The share of points directly labelled by at least one viewpoint (``direct_share``) is
returned and logged: it is what the virtual stations are for.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cubeseg.errors import ConfigError, FormatError
from cubeseg.io.lasplot import (
    STATION_DIMENSION,
    check_merged_cloud,
    read_station_columns,
    station_point_counts,
)
from cubeseg.memory import trim
from cubeseg.pointcloud.arrays import finite_rows
from cubeseg.progress import Progress
from cubeseg.projection.fuse import PlotSettings, fuse_probabilities
from cubeseg.projection.reproject import refine_labels

__all__ = ["ViewpointSums", "label_merged"]

logger = logging.getLogger(__name__)

#: The labelled LAZ's columns read of each viewpoint.
_COLUMNS = ("stem_prob", "n_views", "n_direct")


class ViewpointSums:
    """Running sums of the viewpoints' labels of one cloud, one viewpoint at a time.

    :meth:`add` takes viewpoint ``v``'s columns of its labelled LAZ and its ranges;
    :meth:`fused` is then each point's probability (the mean over the viewpoints that
    labelled it directly; where none did, the mean of the others' finite values; else
    NaN), :attr:`station` its viewpoint for the line-of-sight tests (the nearest that
    labelled it directly, else the nearest that holds it as a valid point; 0 where none
    does).

    Memory: 20 bytes per point (two float32 sums, two uint8 and two uint16 counts, the
    station, its range and whether it labelled the point directly), whatever the number
    of viewpoints.

    Example
    -------
    >>> import numpy as np
    >>> sums = ViewpointSums(2)
    >>> sums.add(0, np.float32([0.9, 0.2]), np.uint8([1, 1]), np.uint8([1, 0]), np.float32([3, 1]))
    >>> sums.add(1, np.float32([0.5, 0.8]), np.uint8([1, 1]), np.uint8([1, 1]), np.float32([1, 5]))
    >>> sums.fused().astype(float).round(2).tolist(), sums.station.tolist()
    ([0.7, 0.8], [1, 1])
    """

    def __init__(self, n_points: int) -> None:
        n = int(n_points)
        self.n_points = n
        self.n_viewpoints = 0
        self._direct_sum = np.zeros(n, dtype=np.float32)
        self._direct = np.zeros(n, dtype=np.uint8)  # viewpoints that labelled it directly
        self._borrowed_sum = np.zeros(n, dtype=np.float32)
        self._borrowed = np.zeros(n, dtype=np.uint8)
        self.n_views = np.zeros(n, dtype=np.uint16)
        self.n_direct = np.zeros(n, dtype=np.uint16)
        self.station = np.zeros(n, dtype=np.uint8)
        self._range = np.full(n, np.inf, dtype=np.float32)
        self._station_direct = np.zeros(n, dtype=bool)
        self.direct_counts: list[int] = []

    def add(
        self,
        viewpoint: int,
        stem_prob: np.ndarray,
        n_views: np.ndarray,
        n_direct: np.ndarray,
        range_m: np.ndarray,
        valid: np.ndarray | None = None,
    ) -> None:
        """Add viewpoint ``viewpoint``'s (N,) ``stem_prob``, ``n_views``, ``n_direct``
        (its labelled LAZ), ``range_m`` (from the viewpoint; its spherical Parquet's
        ``range``) and ``valid`` (None: all)."""
        if not 0 <= int(viewpoint) <= 254:
            raise ValueError(f"viewpoint {viewpoint}: expected 0..254 (a uint8 station)")
        arrays = (stem_prob, n_views, n_direct, range_m) + (() if valid is None else (valid,))
        if {len(a) for a in arrays} != {self.n_points}:
            raise ValueError(
                f"viewpoint {viewpoint}: columns of {[len(a) for a in arrays]} values for "
                f"{self.n_points} points"
            )
        prob = np.asarray(stem_prob, dtype=np.float32)
        finite = np.isfinite(prob)
        direct = (np.asarray(n_direct) > 0) & finite
        self.direct_counts.append(int(np.count_nonzero(direct)))
        self._direct_sum[direct] += prob[direct]
        self._direct[direct] += 1
        borrowed = finite & ~direct
        self._borrowed_sum[borrowed] += prob[borrowed]
        self._borrowed[borrowed] += 1
        del finite, borrowed
        self.n_views += np.asarray(n_views, dtype=np.uint16)
        self.n_direct += np.asarray(n_direct, dtype=np.uint16)
        r = np.asarray(range_m, dtype=np.float32)
        if valid is not None:
            r = np.where(np.asarray(valid, dtype=bool), r, np.float32(np.inf))
        nearer = r < self._range
        # a direct view beats any other; among direct views, or among others, the nearer
        better = np.where(direct, ~self._station_direct | nearer, ~self._station_direct & nearer)
        self.station[better] = int(viewpoint)
        self._range[better] = r[better]
        self._station_direct |= direct
        self.n_viewpoints += 1

    @property
    def directly_labelled(self) -> np.ndarray:
        """(N,) bool: labelled directly by at least one viewpoint."""
        return self._direct > 0

    def fused(self) -> np.ndarray:
        """(N,) float32: the fused probability (NaN where no viewpoint labelled a point)."""
        out = np.full(self.n_points, np.nan, dtype=np.float32)
        direct = self._direct > 0
        out[direct] = self._direct_sum[direct] / self._direct[direct]
        borrowed = ~direct & (self._borrowed > 0)
        out[borrowed] = self._borrowed_sum[borrowed] / self._borrowed[borrowed]
        return out


def _check_inputs(
    viewpoints: Sequence[str], labeled: Sequence[Any], sphericals: Sequence[Any]
) -> None:
    n = len(viewpoints)
    if n < 1 or {len(labeled), len(sphericals)} != {n}:
        raise ConfigError(
            f"label_merged: {n} viewpoints, {len(labeled)} labelled scans and "
            f"{len(sphericals)} spherical Parquets; expected one of each per viewpoint"
        )
    if len(set(viewpoints)) != n:
        raise ConfigError(f"label_merged: viewpoint names {list(viewpoints)} are not unique")
    if n > 255:
        raise ConfigError(f"label_merged: {n} viewpoints; a merged cloud takes at most 255")


def _sum_viewpoints(
    merged_laz: str | os.PathLike[str],
    labeled: Sequence[str | os.PathLike[str]],
    sphericals: Sequence[str | os.PathLike[str]],
    steps: Progress,
) -> tuple[ViewpointSums, np.ndarray]:
    """The viewpoints' running sums, one viewpoint at a time, and whether each point is
    valid in at least one viewpoint's spherical Parquet."""
    from cubeseg.io.stores import open_spherical

    (n,) = station_point_counts([merged_laz])
    counts = station_point_counts(labeled)
    sums = ViewpointSums(n)
    valid_any = np.zeros(n, dtype=bool)
    for i, path in enumerate(labeled):
        sph = open_spherical(sphericals[i], columns=("valid", "range"))
        if counts[i] != n or sph.n_points != n:
            raise FormatError(
                f"the merged cloud {merged_laz} has {n} points but viewpoint {i}'s labelled "
                f"scan {path} {counts[i]} and its spherical Parquet {sphericals[i]} "
                f"{sph.n_points}; every viewpoint must be a scan of the merged cloud, all its "
                "points in its order. Re-run that viewpoint's spherical and reproject rules."
            )
        cols = read_station_columns(path, _COLUMNS, xyz=False)
        sph_cols = sph.read(["valid", "range"])
        valid = np.asarray(sph_cols["valid"], dtype=bool)
        sums.add(i, cols["stem_prob"], cols["n_views"], cols["n_direct"], sph_cols["range"],
                 valid)  # fmt: skip
        valid_any |= valid
        del cols, sph_cols, valid
        trim()
        steps.update(1)
    return sums, valid_any


def label_merged(
    viewpoints: Sequence[str],
    labeled: Sequence[str | os.PathLike[str]],
    sphericals: Sequence[str | os.PathLike[str]],
    merged_laz: str | os.PathLike[str],
    out_laz: str | os.PathLike[str],
    settings: PlotSettings | None = None,
    *,
    ground: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Fuse the virtual stations of a merged cloud into its labelled LAZ.

    Parameters
    ----------
    viewpoints
        The viewpoints' names, in order (the ``station`` dimension's values index it).
    labeled
        Each viewpoint's labelled LAZ: a scan of ``merged_laz`` from that viewpoint, the
        same points in the same order.
    sphericals
        Each viewpoint's spherical Parquet: its ``valid`` flags and ``range`` and, from its
        metadata, the viewpoint's position
        (:func:`cubeseg.inventory.inventory.scanner_position`).
    merged_laz
        The merged cloud (LAS/LAZ) whose points and fields are copied to ``out_laz``.
    out_laz
        The labelled merged cloud, written atomically.
    settings
        :class:`cubeseg.projection.fuse.PlotSettings` (``voxel_m``, ``threshold``,
        ``forbid_ground``, ``refinement``, ``las_classes``); None: the defaults.
    ground
        The merged cloud's ground file (one row per merged point), or None: no ground
        rule, no heights for the refinement's base test.

    Returns
    -------
    dict
        ``viewpoints`` (positions), ``n_points``, ``n_viewpoints``, ``n_direct`` (points
        directly labelled by at least one viewpoint), ``direct_share`` (that over all
        points), ``direct_per_viewpoint``, ``n_borrowed`` (labelled from neighbours only),
        ``n_unlabelled``, ``n_changed`` (points whose label at the threshold the cube
        mean changed), ``n_stem``, ``n_instances``, ``n_ground_unlabelled`` and the
        refinement's counts (``refine_*``).

    Raises
    ------
    FormatError
        A viewpoint's labelled LAZ or spherical Parquet does not hold the merged cloud's
        number of points (the message names the files), or lacks a column; the merged
        cloud already has a dimension ``station``.
    ConfigError
        Not one labelled LAZ and one spherical Parquet per viewpoint, names not unique,
        more than 255 viewpoints.

    Notes
    -----
    Memory for N points: :class:`ViewpointSums` (20 N bytes) and one viewpoint's columns
    at a time (11 N), then the merged cloud's x, y, z (24 N), the cubes' fusion, the
    labels, the ground file's flags and heights and the 3D refinement's, as for
    :func:`cubeseg.projection.fuse.label_plot` on a plot of N points.
    """
    from cubeseg.inventory.inventory import scanner_position
    from cubeseg.io.lasout import write_labeled_las
    from cubeseg.io.stores import read_ground
    from cubeseg.pointcloud.sight import Stations

    cfg = PlotSettings() if settings is None else settings
    _check_inputs(viewpoints, labeled, sphericals)
    check_merged_cloud(merged_laz)
    origins = np.array([scanner_position(p) for p in sphericals], dtype=np.float64)
    steps = Progress(f"merged {Path(out_laz).name}", len(labeled) + 3, unit="steps",
                     logger=logger)  # fmt: skip
    steps.update(0, note="summing the viewpoints' labelled scans")
    sums, valid = _sum_viewpoints(merged_laz, labeled, sphericals, steps)
    point = sums.fused()
    counts = _counts(sums, point, origins)
    n = sums.n_points
    columns = {
        "n_views": np.minimum(sums.n_views, 255).astype(np.uint8),
        "n_direct": np.minimum(sums.n_direct, 255).astype(np.uint8),
        STATION_DIMENSION: sums.station,
    }
    del sums
    trim()
    steps.update(1, note="reading the merged cloud's points, the cubes' fusion")
    xyz = read_station_columns(merged_laz, [])["xyz"]
    xyz[~valid] = np.nan  # valid in no viewpoint: never stem
    del valid
    try:
        fused = fuse_probabilities(xyz, point, cfg.voxel_m)
    except ValueError as e:  # the cubes do not fit: name the merged cloud
        raise ValueError(f"merged cloud {merged_laz}: {e}") from None
    t = float(cfg.threshold)
    with np.errstate(invalid="ignore"):
        counts["n_changed"] = int(np.count_nonzero((point >= t) != (fused >= t)))
        label = (fused >= t).astype(np.uint8)
    columns["stem_prob"] = fused
    del point
    flags = height = keep_off = None
    counts["n_ground_unlabelled"] = 0
    if ground is not None:
        flags, height = read_ground(ground, n)
        trim()  # what the reading freed, before the refinement's peak
        if cfg.forbid_ground:
            counts["n_ground_unlabelled"] = int(np.count_nonzero(label[flags]))
            label[flags] = 0
            keep_off = flags
    steps.update(1, note="the 3D refinement with the viewpoints as stations")
    finite = finite_rows(xyz)
    sight = Stations(origins, columns[STATION_DIMENSION])
    label, instance, refine = refine_labels(
        xyz, label, height, keep_off, cfg.refinement, finite, stations=sight
    )
    del xyz, finite, height
    trim()
    counts.update({f"refine_{k}": v for k, v in refine.items()})
    counts["n_instances"] = refine["kept"]
    counts["n_stem"] = int(np.count_nonzero(label))
    steps.update(1, note="writing the labelled merged cloud")
    columns.update(stem_label=label, stem_instance=instance)
    order = ("stem_prob", "stem_label", "n_views", "n_direct", "stem_instance", STATION_DIMENSION)
    write_labeled_las(merged_laz, out_laz, {k: columns[k] for k in order},
                      las_classes=cfg.las_classes, ground=flags)  # fmt: skip
    steps.update(1)
    steps.close()
    _log(out_laz, counts)
    return counts


def _counts(sums: ViewpointSums, fused: np.ndarray, origins: np.ndarray) -> dict[str, Any]:
    """The fusion's counts of :func:`label_merged`'s summary."""
    direct = sums.directly_labelled
    n_direct = int(np.count_nonzero(direct))
    n_labelled = int(np.count_nonzero(np.isfinite(fused)))
    return {
        "viewpoints": origins.tolist(),
        "n_points": sums.n_points,
        "n_viewpoints": sums.n_viewpoints,
        "n_direct": n_direct,
        "direct_share": n_direct / sums.n_points if sums.n_points else 0.0,
        "direct_per_viewpoint": list(sums.direct_counts),
        "n_borrowed": n_labelled - n_direct,
        "n_unlabelled": sums.n_points - n_labelled,
    }


def _log(out_laz: str | os.PathLike[str], counts: dict[str, Any]) -> None:
    logger.info(
        "%s: %d points, %.1f %% directly labelled by at least one of %d viewpoints (%d "
        "labelled from neighbours only, %d by none), %d stem in %d instances, %d more were "
        "ground",
        Path(out_laz).name, counts["n_points"], 100 * counts["direct_share"],
        counts["n_viewpoints"], counts["n_borrowed"], counts["n_unlabelled"], counts["n_stem"],
        counts["n_instances"], counts["n_ground_unlabelled"],
    )  # fmt: skip
