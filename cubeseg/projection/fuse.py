"""A plot of several stations labelled as one cloud (docs/plots.md).

Each station is projected, segmented and reprojected on its own, as a single scan is
(:func:`cubeseg.projection.reproject.label_scan`: its labelled LAZ). :func:`label_plot` then
puts the stations' points together in the plot frame and

1. **fuses** the stations' probabilities (:func:`fuse_probabilities`): a point takes the
   mean stem probability of the labelled points of every station in its cube of
   ``voxel_m``. Each point counts once, so a station counts as much as it has points
   there: the station nearer to a place samples it more densely and outweighs a farther
   one, and where two stations see a place alike, their network errors average out.
2. labels the points at the threshold, without the ground (``ground.forbid_stem``), and runs
   the 3D refinement and completion on the plot cloud, the line-of-sight tests from every
   station (:class:`cubeseg.pointcloud.sight.Stations`): a tree seen from three stations is
   one instance.
3. writes one labelled LAZ of every point of every station
   (:func:`cubeseg.io.lasplot.write_plot_las`).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cubeseg.errors import ConfigError, FormatError
from cubeseg.io.lasplot import read_station_columns, station_point_counts, write_plot_las
from cubeseg.memory import trim
from cubeseg.pointcloud.arrays import cell_range, finite_rows
from cubeseg.progress import Progress
from cubeseg.projection.reproject import refine_labels

__all__ = ["PlotSettings", "fuse_probabilities", "label_plot"]

logger = logging.getLogger(__name__)

#: Points per block where a whole-cloud pass needs temporaries (bounds their memory).
_BLOCK = 1 << 20


@dataclass(frozen=True)
class PlotSettings:
    """Settings of :func:`label_plot`.

    Attributes
    ----------
    voxel_m
        Cube size of the fusion (config ``fusion.voxel_m``); 0 keeps each point's own
        station's probability.
    threshold
        Stem at ``stem_prob >= threshold`` (config ``reprojection.threshold``).
    forbid_ground
        Ground points are never stem (config ``ground.forbid_stem``).
    refinement
        Config ``refinement`` without ``enabled``, or None (every cluster an instance).
    las_classes
        Config ``reprojection.las_classes``.
    """

    voxel_m: float = 0.05
    threshold: float = 0.5
    forbid_ground: bool = True
    refinement: Mapping[str, Any] | None = None
    las_classes: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        if not (np.isfinite(self.voxel_m) and self.voxel_m >= 0):
            raise ConfigError(f"fusion.voxel_m is {self.voxel_m!r}; expected a number >= 0 (m)")
        if not 0.0 <= float(self.threshold) <= 1.0:
            raise ConfigError(
                f"reprojection.threshold is {self.threshold!r}; expected a number in [0, 1]"
            )


def fuse_probabilities(xyz: np.ndarray, prob: np.ndarray, voxel_m: float) -> np.ndarray:
    """Each point's mean of the finite ``prob`` of the points in its cube of ``voxel_m``.

    ``xyz`` (N, 3) float64 (NaN rows: invalid points, which keep their own value), ``prob``
    (N,) float32 with NaN where no view labelled a point. A cube with no finite probability
    keeps NaN. ``voxel_m`` 0 returns a copy of ``prob``.

    Notes
    -----
    Linear in N: one in-place sort of one uint64 per point, the cube's key above the
    point's row (so that within a cube the rows come in their order), then passes over the
    sorted keys in blocks. Each cube's sum is added in row order, in float64: the same
    means, bit for bit, as ``np.bincount`` over the cubes. Memory: the result (4 bytes a
    point), the keys (8) and the finite rows' flags (1), 16 bytes per occupied cube, and
    temporaries of one block.
    """
    out = np.array(prob, dtype=np.float32, copy=True)
    if voxel_m == 0 or len(out) == 0:
        return out
    finite = finite_rows(xyz)
    bounds = _cell_bounds(xyz, finite, float(voxel_m))
    if bounds is None:
        return out
    keys, row_bits = _cube_keys(xyz, finite, float(voxel_m), bounds)
    del finite
    keys.sort()
    _cube_means(keys, row_bits, out)
    return out


def _cell_bounds(
    xyz: np.ndarray, finite: np.ndarray, voxel_m: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """The lowest cube and the cubes' span ``(3,)`` int64 each over the ``finite`` rows, or
    None where there is none; ValueError when the cubes would not fit the sort's keys."""
    extent = cell_range(xyz, voxel_m, finite)
    if extent is None:
        return None
    lo, hi = extent
    span = hi - lo + 1
    room = 2.0 ** (64 - _row_bits(xyz.shape[0]))
    if float(span[0]) * float(span[1]) * float(span[2]) > room:
        raise ValueError(
            f"the cloud spans {span.tolist()} cubes of {voxel_m} m: too many for "
            f"{xyz.shape[0]} points (at most {room:.3g} cubes); use larger cubes "
            "(fusion.voxel_m) or a smaller plot"
        )
    return lo, span


def _cells(xyz: np.ndarray, rows: np.ndarray, voxel_m: float) -> np.ndarray:
    return np.floor(xyz[rows] / voxel_m).astype(np.int64)


def _row_bits(n: int) -> int:
    """Bits of a row index of a cloud of ``n`` points (1 at least)."""
    return max(1, int(n - 1).bit_length())


def _cube_keys(
    xyz: np.ndarray, finite: np.ndarray, voxel_m: float, bounds: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, int]:
    """``(M,)`` uint64 of the ``M`` finite rows, in row order: each one's cube (numbered
    from ``bounds``, x major) shifted above its row index; and the bits of the row."""
    lo, span = bounds
    bits = _row_bits(xyz.shape[0])
    keys = np.empty(int(np.count_nonzero(finite)), dtype=np.uint64)
    done = 0
    for s in range(0, xyz.shape[0], _BLOCK):
        rows = s + np.flatnonzero(finite[s : s + _BLOCK])
        c = _cells(xyz, rows, voxel_m) - lo
        cube = (c[:, 0] * span[1] + c[:, 1]) * span[2] + c[:, 2]
        keys[done : done + rows.size] = (cube.astype(np.uint64) << np.uint64(bits)) | rows.astype(
            np.uint64
        )
        done += rows.size
    return keys, bits


def _cube_means(keys: np.ndarray, row_bits: int, out: np.ndarray) -> None:
    """Write each cube's mean of the finite ``out`` into ``out`` at its rows (``keys``
    sorted, as :func:`_cube_keys` makes them): three passes over the keys in blocks
    (count the cubes, sum them in row order, write the means)."""
    shift, mask = np.uint64(row_bits), np.uint64((1 << row_bits) - 1)

    def blocks() -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """(cube number 0.., row) of each key, a block at a time."""
        first, last = 0, None
        for s in range(0, keys.size, _BLOCK):
            cube = keys[s : s + _BLOCK] >> shift
            new = np.empty(cube.size, dtype=bool)
            new[0] = last is None or cube[0] != last
            np.not_equal(cube[1:], cube[:-1], out=new[1:])
            number = first + np.cumsum(new) - 1
            first, last = int(number[-1]) + 1, cube[-1]
            yield number, (keys[s : s + _BLOCK] & mask).astype(np.intp)

    n_cubes = 0
    for number, _ in blocks():
        n_cubes = int(number[-1]) + 1
    sums = np.zeros(n_cubes)
    counts = np.zeros(n_cubes)
    for number, rows in blocks():
        p = out[rows].astype(np.float64)
        ok = np.isfinite(p)
        np.add.at(sums, number, np.where(ok, p, 0.0))
        np.add.at(counts, number, ok.astype(np.float64))
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = sums / counts  # NaN where the cube has no labelled point
    del sums, counts
    for number, rows in blocks():
        out[rows] = mean[number].astype(np.float32)


@dataclass
class _PlotPoints:
    xyz: np.ndarray
    prob: np.ndarray
    station: np.ndarray
    ground: np.ndarray | None
    height: np.ndarray | None


def _read_stations(
    labeled: Sequence[str | os.PathLike[str]],
    sphericals: Sequence[str | os.PathLike[str]],
    grounds: Sequence[str | os.PathLike[str]] | None,
) -> _PlotPoints:
    """The stations' points (plot frame; invalid ones NaN), probabilities, station indices
    and ground."""
    from cubeseg.io.stores import open_spherical, read_ground

    counts = station_point_counts(labeled)
    n = sum(counts)
    xyz = np.empty((n, 3), dtype=np.float64)
    prob = np.empty(n, dtype=np.float32)
    station = np.repeat(np.arange(len(labeled), dtype=np.uint8), counts)
    ground = None if grounds is None else np.empty(n, dtype=bool)
    height = None if grounds is None else np.empty(n, dtype=np.float32)
    start = 0
    for i, path in enumerate(labeled):
        sph = open_spherical(sphericals[i], columns=("valid",))
        if sph.n_points != counts[i]:
            raise FormatError(
                f"labelled scan {path} has {counts[i]} points but the spherical Parquet "
                f"{sphericals[i]} {sph.n_points}; they are not of the same station. Re-run "
                "the reproject rule on it."
            )
        stop = start + counts[i]
        read_station_columns(
            path, ["stem_prob"], out={"xyz": xyz[start:stop], "stem_prob": prob[start:stop]}
        )  # into the plot's arrays: no copy of the station's
        valid = np.asarray(sph.read(["valid"])["valid"], dtype=bool)
        xyz[start:stop][~valid] = np.nan  # no return: never fused, never stem
        del valid
        if grounds is not None:
            g, h = read_ground(grounds[i], counts[i])
            ground[start:stop], height[start:stop] = g, h  # type: ignore[index]
        start = stop
    return _PlotPoints(xyz, prob, station, ground, height)


def _changed(own: np.ndarray, fused: np.ndarray, threshold: float) -> int:
    """The points on the other side of ``threshold`` after the fusion than before (in
    blocks: no whole-plot temporaries)."""
    n = 0
    with np.errstate(invalid="ignore"):
        for s in range(0, len(own), _BLOCK):
            n += int(np.count_nonzero((own[s : s + _BLOCK] >= threshold)
                                      != (fused[s : s + _BLOCK] >= threshold)))  # fmt: skip
    return n


def _check_inputs(
    stations: Sequence[str],
    labeled: Sequence[Any],
    sphericals: Sequence[Any],
    grounds: Sequence[Any] | None,
) -> None:
    n = len(stations)
    sizes = {len(labeled), len(sphericals), n if grounds is None else len(grounds)}
    if n < 1 or sizes != {n}:
        raise ConfigError(
            f"label_plot: {n} stations, {len(labeled)} labelled scans, {len(sphericals)} "
            f"spherical Parquets and {'no' if grounds is None else len(grounds)} ground "
            "files; expected one of each per station"
        )
    if len(set(stations)) != n:
        raise ConfigError(f"label_plot: station names {list(stations)} are not unique")
    if n > 255:
        raise ConfigError(f"label_plot: {n} stations; a plot holds at most 255")


def label_plot(
    stations: Sequence[str],
    labeled: Sequence[str | os.PathLike[str]],
    sphericals: Sequence[str | os.PathLike[str]],
    out_path: str | os.PathLike[str],
    settings: PlotSettings | None = None,
    *,
    grounds: Sequence[str | os.PathLike[str]] | None = None,
) -> dict[str, Any]:
    """Fuse a plot's stations into one labelled cloud and write its LAZ.

    Parameters
    ----------
    stations
        The stations' names, in the plot's order (the ``station`` dimension's values index
        it).
    labeled
        Each station's labelled LAZ (``results/labeled/{model}/{station}.laz``), all in the
        plot frame.
    sphericals
        Each station's spherical Parquet (``results/spherical/{station}.parquet``): its
        ``valid`` flags, and its scanner position in the plot frame
        (:func:`cubeseg.inventory.inventory.scanner_position`).
    out_path
        The plot's labelled LAZ (``results/labeled/{model}/{plot}.laz``), written atomically.
    settings
        :class:`PlotSettings`; None: the defaults.
    grounds
        Each station's ground file (``results/ground/{station}.parquet``), or None: no
        ground rule, no heights for the refinement's base test.

    Returns
    -------
    dict
        ``scanners`` (each station's position), ``n_points``, ``n_stations``, ``n_changed`` (points whose label the fusion changed
        against their own station's at the threshold), ``n_stem``, ``n_instances``,
        ``n_ground_unlabelled`` and the refinement's counts (``refine_*``).
    """
    from cubeseg.inventory.inventory import scanner_position
    from cubeseg.pointcloud.sight import Stations

    cfg = PlotSettings() if settings is None else settings
    _check_inputs(stations, labeled, sphericals, grounds)
    scanners = np.array([scanner_position(p) for p in sphericals], dtype=np.float64)
    steps = Progress(f"plot {Path(out_path).name}", 4, unit="steps", logger=logger)
    steps.update(0, note="reading the stations' labelled scans")
    pts = _read_stations(labeled, sphericals, grounds)
    trim()  # the readers' freed buffers
    xyz, station, ground, height = pts.xyz, pts.station, pts.ground, pts.height
    steps.update(1, note="fusing the stations' probabilities")
    try:
        fused = fuse_probabilities(xyz, pts.prob, cfg.voxel_m)
    except ValueError as e:  # the cubes do not fit: name the plot's files
        names = ", ".join(str(p) for p in labeled)
        raise ValueError(f"plot {out_path} (stations {names}): {e}") from None
    t = float(cfg.threshold)
    counts: dict[str, Any] = {
        "scanners": scanners.tolist(),
        "n_points": int(len(fused)),
        "n_stations": len(stations),
        "n_changed": _changed(pts.prob, fused, t),
        "n_ground_unlabelled": 0,
    }
    del pts  # the stations' own probabilities
    label = np.empty(len(fused), dtype=np.uint8)
    with np.errstate(invalid="ignore"):
        np.greater_equal(fused, t, out=label.view(np.bool_))
    keep_off = None
    if ground is not None and cfg.forbid_ground:
        counts["n_ground_unlabelled"] = int(np.count_nonzero(label[ground]))
        label[ground] = 0
        keep_off = ground
    steps.update(1, note="the 3D refinement on the plot cloud")
    finite = finite_rows(xyz)
    sight = Stations(scanners, station)
    label, instance, refine = refine_labels(
        xyz, label, height, keep_off, cfg.refinement, finite, stations=sight
    )
    del finite, xyz, height, sight, station  # not needed to write the LAZ
    trim()
    counts.update({f"refine_{k}": v for k, v in refine.items()})
    counts["n_instances"] = refine["kept"]
    counts["n_stem"] = int(np.count_nonzero(label))
    steps.update(1, note="writing the plot's labelled LAZ")
    written = write_plot_las(
        labeled,
        out_path,
        {"stem_prob": fused, "stem_label": label, "stem_instance": instance},
        stations,
        las_classes=cfg.las_classes,
        ground=ground,
    )
    if written != counts["n_points"]:
        raise FormatError(
            f"{out_path}: {written} points written for {counts['n_points']} read; a station's "
            "labelled scan changed while the plot was written. Re-run the plot."
        )
    steps.update(1)
    steps.close()
    logger.info(
        "%s: %d points of %d stations, %d changed label in the fusion, %d stem in %d "
        "instances, %d more were ground",
        Path(out_path).name, counts["n_points"], counts["n_stations"], counts["n_changed"],
        counts["n_stem"], counts["n_instances"], counts["n_ground_unlabelled"],
    )  # fmt: skip
    return counts
