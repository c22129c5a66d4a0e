"""Tree inventory of a labelled scan: one row per predicted stem (``docs/inventory.md``).

Each stem instance of the labelled LAZ (``stem_instance`` > 0) gives a row with its
position at breast height (1.3 m above the ground) and at the ground, its diameter at
breast height (DBH) from a robust circle fit to a thin slice of its points, the fit's
quality figures, and why a DBH is missing where none can be trusted.

```python
from cubeseg.inventory.inventory import write_inventory
summary = write_inventory("results/labeled/dataset1/plot1.laz", "results/ground/plot1.parquet",
                          "results/spherical/plot1.parquet", "results/inventory/dataset1/plot1.csv")
```

A plot of several registered stations, concatenated into one labelled LAZ with a
``station`` dimension, is measured with every station's view of each stem:

```python
from cubeseg.inventory.inventory import write_plot_inventory
summary = write_plot_inventory("plot.laz", ["st0.ground.parquet", "st1.ground.parquet"],
                               ["st0.parquet", "st1.parquet"], "plot.csv", "plot.gpkg")
```

The package by step: :mod:`cubeseg.inventory.fitting` (circle and cylinder fits),
:mod:`cubeseg.inventory.stem` (one stem: slices, fits, checks, position),
:mod:`cubeseg.inventory.table` (the CSV's columns, reading it), this module (one scan:
or one plot of several stations: reading the labelled LAZ, writing the CSV and GeoPackage),
:mod:`cubeseg.inventory.merged` (a merged cloud measured from its virtual stations),
:mod:`cubeseg.inventory.inventory_metrics` (scoring against the truth) and
:mod:`cubeseg.inventory.gpkg` (the GeoPackage writer).
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import laspy
import numpy as np
import pandas as pd

from cubeseg.errors import FormatError, ScanReadError
from cubeseg.inventory.stem import check_settings, measure_stem
from cubeseg.inventory.table import inventory_frame
from cubeseg.io.files import atomic_output
from cubeseg.io.lasplot import STATION_DIMENSION
from cubeseg.progress import Progress

__all__ = ["scanner_position", "tree_inventory", "write_inventory", "write_plot_inventory"]

log = logging.getLogger(__name__)

_LAZ_CHUNK = 2_000_000


def tree_inventory(
    xyz: np.ndarray,
    height_m: np.ndarray,
    instance: np.ndarray,
    stem_prob: np.ndarray | None = None,
    *,
    scanner_xy: Sequence[float] | None = None,
    ground_xyz: np.ndarray | None = None,
    stations: np.ndarray | None = None,
    scanners_xy: np.ndarray | None = None,
    **settings: Any,
) -> pd.DataFrame:
    """The inventory table of one scan's, or one plot's, stem points (one row per instance).

    Parameters
    ----------
    xyz
        (M, 3) float64 stem points.
    height_m
        (M,) height above ground of each (NaN where unknown).
    instance
        (M,) stem instance id of each (> 0; points with 0 are ignored).
    stem_prob
        (M,) stem probability of each, or None (``mean_stem_prob`` empty).
    scanner_xy
        Horizontal scanner position in the points' coordinates; None: (0, 0). Not with
        ``stations``.
    ground_xyz
        (G, 3) the scan's ground points, for the stems' local ground elevation
        (``local_ground``); None: the heights' terrain model.
    stations, scanners_xy
        A plot of several registered stations: (M,) the index of each point's station and
        (S, 2) the stations' horizontal positions (or (S, 3); z is not used). Each stem is
        measured from every station that saw it, each point with its own station's
        position (:func:`cubeseg.inventory.stem.measure_stem`); a stem seen from one station
        gets exactly the row that station's scan alone gives. None: one scanner.
    **settings
        See :data:`INVENTORY_DEFAULTS`.

    Returns
    -------
    pandas.DataFrame
        :data:`INVENTORY_COLUMNS`, rows in ``tree_id`` order.

    Notes
    -----
    Memory: the points (40 bytes each), a KD-tree of the ground points' x, y (about
    40 bytes per ground point) and one stem's fits at a time.
    """
    s = check_settings(settings)
    xyz = np.asarray(xyz, dtype=np.float64)
    inst = np.asarray(instance).astype(np.int64)
    h = np.asarray(height_m, dtype=np.float64)
    if xyz.shape != (len(inst), 3) or h.shape != inst.shape:
        raise ValueError(
            f"xyz {xyz.shape}, height_m {h.shape} and instance {inst.shape} must be (M, 3), "
            "(M,) and (M,) for the same M points"
        )
    prob = None if stem_prob is None else np.asarray(stem_prob, dtype=np.float64)
    if stations is None:
        if scanners_xy is not None:
            raise ValueError("scanners_xy needs stations, the station of each point")
        scanner_xy = (0.0, 0.0) if scanner_xy is None else scanner_xy
    else:
        if scanner_xy is not None:
            raise ValueError(
                "give scanner_xy (one scanner) or stations and scanners_xy (a plot), not both"
            )
        stations, scanners_xy = _check_stations(stations, scanners_xy, len(inst))
    keep = inst > 0
    order = np.argsort(inst[keep], kind="stable")
    idx = np.flatnonzero(keep)[order]
    ids, starts = np.unique(inst[idx], return_index=True)
    ends = np.append(starts[1:], len(idx))
    gtree = None
    if ground_xyz is not None and len(ground_xyz) and s["local_ground"]:
        from scipy.spatial import cKDTree

        ground_xyz = np.asarray(ground_xyz, dtype=np.float64)
        gtree = cKDTree(ground_xyz[:, :2], balanced_tree=False, compact_nodes=False)
    rows = []
    progress = Progress("fitting the stems", len(ids), unit="stems", logger=log)
    for tid, a, b in zip(ids, starts, ends, strict=True):
        pts = idx[a:b]
        row = measure_stem(
            xyz[pts],
            h[pts],
            scanner_xy=scanner_xy if stations is None else scanners_xy[stations[pts]],
            ground_xyz=ground_xyz,
            ground_tree=gtree,
            seed=int(tid),
            **s,
        )
        row["tree_id"] = int(tid)
        row["n_stem_points"] = int(b - a)
        if prob is not None and np.isfinite(prob[pts]).any():
            row["mean_stem_prob"] = float(np.nanmean(prob[pts]))
        else:
            row["mean_stem_prob"] = np.nan
        rows.append(row)
        progress.update(1)
    progress.close()
    return inventory_frame(rows)


def _check_stations(
    stations: np.ndarray, scanners_xy: np.ndarray | None, n: int
) -> tuple[np.ndarray, np.ndarray]:
    """``stations`` as (M,) int64 indices into ``scanners_xy`` (S, 2), both checked."""
    if scanners_xy is None:
        raise ValueError("stations needs scanners_xy, the (S, 2) positions of the stations")
    xy = np.asarray(scanners_xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] not in (2, 3) or not len(xy) or not np.isfinite(xy).all():
        raise ValueError(
            f"scanners_xy has shape {xy.shape} (or values that are not finite); expected "
            "(S, 2) finite positions, one row per station"
        )
    st = np.asarray(stations)
    if st.shape != (n,) or (st.size and not np.issubdtype(st.dtype, np.integer)):
        raise ValueError(
            f"stations has shape {st.shape} and dtype {st.dtype}; expected ({n},) integers, "
            "the station of each point"
        )
    st = st.astype(np.int64)
    if st.size and (st.min() < 0 or st.max() >= len(xy)):
        raise ValueError(
            f"stations run from {st.min()} to {st.max()}, but scanners_xy holds {len(xy)} "
            f"stations; expected indices 0..{len(xy) - 1}"
        )
    return st, xy[:, :2]


def scanner_position(spherical_parquet: str | os.PathLike[str]) -> np.ndarray:
    """The scanner's position (3,) in the scan file's coordinates, from the spherical Parquet.

    The spherical stage stores the configured ``origin`` and ``yaw_deg`` and the file's own
    pose (E57 pose, PTX transform) in its metadata: the scanner sits at the configured
    origin of the pose-undone frame, ``R(q) origin + t`` in the file's coordinates.
    """
    import json

    from cubeseg.io.pose import quaternion_to_matrix
    from cubeseg.io.stores import parquet_metadata

    try:
        meta = parquet_metadata(spherical_parquet)
    except Exception as exc:
        raise FormatError(
            f"{spherical_parquet}: cannot read the spherical Parquet ({exc}); re-run the "
            "spherical rule."
        ) from exc
    if "cubeseg.origin" not in meta:
        raise FormatError(
            f"{spherical_parquet}: no cubeseg.origin in the Parquet metadata; expected a file "
            "written by cubeseg's spherical rule. Re-run it."
        )
    origin = np.asarray(json.loads(meta["cubeseg.origin"]), dtype=np.float64)
    pose = json.loads(meta.get("cubeseg.pose", "null"))
    if pose:
        rot = quaternion_to_matrix(pose["rotation"])
        return rot @ origin + np.asarray(pose["translation"], dtype=np.float64)
    return origin


def _point_count(path: str | os.PathLike[str]) -> int:
    try:
        with laspy.open(str(path)) as reader:
            return int(reader.header.point_count)
    except Exception as exc:
        raise ScanReadError(
            f"{path}: cannot open the labelled scan ({exc}); re-run the reproject rule."
        ) from exc


@dataclass
class _StemPoints:
    xyz: np.ndarray  # (M, 3) float64 stem points
    instance: np.ndarray  # (M,) int64
    prob: np.ndarray  # (M,) float32, NaN without stem_prob
    index: np.ndarray  # (M,) int64 position in the scan
    ground_xyz: np.ndarray  # (G, 3) float64 ground points (empty without a ground mask)
    n_points: int
    header: laspy.LasHeader
    station: np.ndarray | None = None  # (M,) uint8 station of each (plots only)


class _Layout(Protocol):
    """How a labelled LAZ of several stations holds them (a plot's concatenated stations,
    :class:`_PlotStations`, or a merged cloud's viewpoints,
    :class:`cubeseg.inventory.merged._MergedStations`)."""

    def missing_station(self, path: str | os.PathLike[str], names: set[str]) -> FormatError:
        """The error for a LAZ without the ``station`` dimension."""

    def check_rows(self, station: np.ndarray, first_row: int, path: str | os.PathLike[str]) -> None:
        """FormatError unless ``station``, the values of rows ``first_row...``, fit."""


@dataclass(frozen=True)
class _PlotStations:
    """A plot's stations: where each one's points end in the plot LAZ, and their files."""

    ends: np.ndarray  # (S,) int64 cumulative point counts (station i: ends[i-1]..ends[i])
    scanners_xy: np.ndarray  # (S, 2) float64 horizontal scanner positions
    labels: tuple[str, ...]  # "station i (ground file, spherical file)", for messages

    def start(self, i: int) -> int:
        return 0 if i == 0 else int(self.ends[i - 1])

    def missing_station(self, path: str | os.PathLike[str], names: set[str]) -> FormatError:
        return FormatError(
            f"{path}: the plot's labelled scan has no station dimension (found "
            f"{', '.join(sorted(names))}); expected the {len(self.ends)} stations' points "
            "concatenated in station order with an extra dimension station (uint8, the "
            "index of each point's station: 0 for the first). Add it, or measure each "
            "station's scan alone with write_inventory."
        )

    def check_rows(self, station: np.ndarray, first_row: int, path: str | os.PathLike[str]) -> None:
        _check_station_rows(station, first_row, self, path)


def _labelled_header(
    path: str | os.PathLike[str], plot: _Layout | None
) -> tuple[laspy.LasHeader, set[str]]:
    """The labelled LAZ's header and dimension names, checked to hold ``stem_instance``
    (and ``station`` for a plot)."""
    try:
        reader = laspy.open(str(path))
    except Exception as exc:
        raise ScanReadError(
            f"{path}: cannot open the labelled scan ({exc}); re-run the reproject rule."
        ) from exc
    with reader:
        names = set(reader.header.point_format.dimension_names)
        header = reader.header
    if "stem_instance" not in names:
        raise FormatError(
            f"{path}: the labelled scan has no stem_instance dimension (found "
            f"{', '.join(sorted(names))}); expected a file written by the reproject rule. "
            "Re-run it."
        )
    if plot is not None and STATION_DIMENSION not in names:
        raise plot.missing_station(path, names)
    return header, names


def _check_station_rows(
    station: np.ndarray, first_row: int, plot: _PlotStations, path: str | os.PathLike[str]
) -> None:
    """Each point's ``station`` must be the station whose files hold its row."""
    end = first_row + len(station)
    i = int(np.searchsorted(plot.ends, first_row, side="right"))
    lo = first_row
    while lo < end and i < len(plot.ends):
        hi = min(int(plot.ends[i]), end)
        part = station[lo - first_row : hi - first_row]
        bad = np.flatnonzero(part != i)
        if bad.size:
            j = lo + int(bad[0])
            raise FormatError(
                f"{path}: point {j} has station {int(part[bad[0]])}, but it is point "
                f"{j - plot.start(i)} of {plot.labels[i]}; expected the stations' points "
                "concatenated in station order (station 0's first), each with its index in "
                "the station list. Check the order of the ground and spherical files."
            )
        lo, i = hi, i + 1


def _read_stem_points(
    path: str | os.PathLike[str],
    ground: np.ndarray | None = None,
    plot: _Layout | None = None,
) -> _StemPoints:
    """The stem points (``stem_instance > 0``) of a labelled LAZ, and its ground points.

    ``ground`` is the (N,) ground flag of every point in the LAZ's order (the ground file);
    the points it flags are returned as ``ground_xyz``. With ``plot`` the LAZ is a plot's
    or a merged cloud's (its ``station`` dimension checked against the stations' rows or
    the viewpoints, returned as ``station``).
    """
    header, names = _labelled_header(path, plot)
    has_prob = "stem_prob" in names
    sel = (
        laspy.DecompressionSelection.XY_RETURNS_CHANNEL
        | laspy.DecompressionSelection.Z
        | laspy.DecompressionSelection.ALL_EXTRA_BYTES
    )
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("xyz", "i", "p", "idx", "g", "s")}
    n = 0
    progress = Progress(f"reading {Path(path).name}", int(header.point_count), logger=log)
    try:
        with laspy.open(str(path), decompression_selection=sel) as reader:
            for chunk in reader.chunk_iterator(_LAZ_CHUNK):
                inst = np.asarray(chunk["stem_instance"])
                m = len(inst)
                if ground is not None and n + m > len(ground):
                    raise FormatError(
                        f"{path} has more points than the ground file's {len(ground)}; they "
                        "are not of the same scan. Re-run the reproject rule."
                    )
                keep = np.flatnonzero(inst > 0)
                if plot is not None:
                    station = np.asarray(chunk[STATION_DIMENSION])
                    plot.check_rows(station, n, path)
                    parts["s"].append(station[keep])
                gmask = None if ground is None else ground[n : n + m]
                if keep.size or (gmask is not None and gmask.any()):
                    xyz_all = np.column_stack(
                        [np.asarray(getattr(chunk, c), dtype=np.float64) for c in "xyz"]
                    )
                    if gmask is not None and gmask.any():
                        parts["g"].append(xyz_all[gmask])
                if keep.size:
                    parts["xyz"].append(xyz_all[keep])
                    parts["i"].append(inst[keep].astype(np.int64))
                    if has_prob:
                        parts["p"].append(np.asarray(chunk["stem_prob"])[keep])
                    parts["idx"].append(keep + n)
                n += m
                progress.update(m)
        progress.close()
    except (laspy.errors.LaspyException, ValueError, OSError) as exc:
        if isinstance(exc, FormatError):
            raise
        raise ScanReadError(
            f"{path}: reading the labelled scan failed ({exc}); the file may be truncated. "
            "Delete it and re-run the reproject rule."
        ) from exc

    def cat(key: str, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
        return np.concatenate(parts[key]) if parts[key] else np.empty(shape, dtype=dtype)

    inst = cat("i", (0,), np.int64)
    return _StemPoints(
        xyz=cat("xyz", (0, 3), np.float64),
        instance=inst,
        prob=cat("p", (0,), np.float32) if has_prob else np.full(len(inst), np.nan, np.float32),
        index=cat("idx", (0,), np.int64),
        ground_xyz=cat("g", (0, 3), np.float64),
        n_points=n,
        header=header,
        station=cat("s", (0,), np.uint8) if plot is not None else None,
    )


def _same_scan_points(
    labeled_laz: str | os.PathLike[str], spherical_parquet: str | os.PathLike[str]
) -> int:
    """The labelled LAZ's number of points, checked to be the spherical Parquet's."""
    from cubeseg.io.stores import parquet_num_rows

    n = _point_count(labeled_laz)
    try:
        n_sph = parquet_num_rows(spherical_parquet)
    except Exception as exc:
        raise FormatError(
            f"{spherical_parquet}: cannot read the spherical Parquet ({exc}); re-run the "
            "spherical rule."
        ) from exc
    if n_sph != n:
        raise FormatError(
            f"labelled scan {labeled_laz} has {n} points but the spherical Parquet "
            f"{spherical_parquet} {n_sph}; they are not of the same scan. Re-run the reproject "
            "rule on this scan."
        )
    return n


def _write_tables(
    df: pd.DataFrame,
    header: laspy.LasHeader,
    out_csv: str | os.PathLike[str],
    out_gpkg: str | os.PathLike[str] | None,
    layer: str,
) -> Any:
    """Write the CSV and, when asked, the GeoPackage (in the LAS header's CRS); the CRS."""
    from cubeseg.inventory.gpkg import crs_from_las_header, write_points_gpkg

    with atomic_output(out_csv) as tmp:
        df.to_csv(tmp, index=False, float_format="%.4f", na_rep="")
    crs = crs_from_las_header(header)
    if out_gpkg is not None:
        write_points_gpkg(
            out_gpkg,
            df,
            layer=layer,
            crs=crs,
            identifier=f"{Path(out_csv).parent.name}/{Path(out_csv).stem} trees",
        )
    return crs


def write_inventory(
    labeled_laz: str | os.PathLike[str],
    ground_parquet: str | os.PathLike[str],
    spherical_parquet: str | os.PathLike[str],
    out_csv: str | os.PathLike[str],
    out_gpkg: str | os.PathLike[str] | None = None,
    *,
    layer: str = "trees",
    **settings: Any,
) -> dict[str, Any]:
    """Write the inventory of one labelled scan as CSV (and GeoPackage).

    Parameters
    ----------
    labeled_laz
        ``results/labeled/{model}/{scan}.laz`` (``x, y, z``, ``stem_instance``,
        ``stem_prob``; only these layers are decompressed).
    ground_parquet
        ``results/ground/{scan}.parquet``: one row per point of the scan in the same order
        as the labelled LAZ (both follow the spherical Parquet's rows, which are the scan's
        records in source order), ``height_m`` is read.
    spherical_parquet
        ``results/spherical/{scan}.parquet``: only its metadata (the scanner's position,
        :func:`scanner_position`, and the number of points) is read.
    out_csv
        ``results/inventory/{model}/{scan}.csv``, written atomically.
    out_gpkg
        ``results/inventory/{model}/{scan}.gpkg`` (points at breast height, the CSV's
        columns as attributes, the LAS header's CRS when it has one), or None.
    layer
        Name of the GeoPackage layer.
    **settings
        See :data:`INVENTORY_DEFAULTS`.

    Returns
    -------
    dict
        ``csv``, ``gpkg``, ``rows``, ``with_dbh``, ``n_points``, ``n_stem_points``,
        ``crs`` (EPSG code or None), ``seconds``.

    Raises
    ------
    FormatError
        The labelled LAZ lacks ``stem_instance``, or the three files disagree on the number
        of points (they are not of the same scan).

    Notes
    -----
    Memory: the stem points only (about 40 bytes each) plus the ground file's heights
    (4 bytes per point of the scan) and one 2 M point LAZ chunk.
    """
    from cubeseg.io.stores import read_ground

    t0 = time.perf_counter()
    s = check_settings(settings)
    n = _same_scan_points(labeled_laz, spherical_parquet)
    ground, height = read_ground(ground_parquet, n)
    pts = _read_stem_points(labeled_laz, ground if s["local_ground"] else None)
    del ground
    scanner = scanner_position(spherical_parquet)
    df = tree_inventory(
        pts.xyz,
        height[pts.index],
        pts.instance,
        pts.prob,
        scanner_xy=scanner[:2],
        ground_xyz=pts.ground_xyz,
        **s,
    )
    crs = _write_tables(df, pts.header, out_csv, out_gpkg, layer)
    summary = {
        "csv": str(out_csv),
        "gpkg": None if out_gpkg is None else str(out_gpkg),
        "rows": int(len(df)),
        "with_dbh": int(np.isfinite(df["dbh_m"]).sum()),
        "n_points": int(n),
        "n_stem_points": int(len(pts.instance)),
        "n_ground_points": int(len(pts.ground_xyz)),
        "crs": None if crs is None else crs.epsg,
        "seconds": time.perf_counter() - t0,
    }
    log.info(
        "%s: %d trees (%d with a DBH) from %d stem points of %d, %.1f s",
        labeled_laz,
        summary["rows"],
        summary["with_dbh"],
        summary["n_stem_points"],
        n,
        summary["seconds"],
    )
    return summary


def _plot_stations(
    labeled_laz: str | os.PathLike[str],
    ground_parquets: Sequence[str | os.PathLike[str]],
    spherical_parquets: Sequence[str | os.PathLike[str]],
) -> _PlotStations:
    """The plot's stations from their files, checked against the plot LAZ's point count."""
    from cubeseg.io.stores import parquet_num_rows

    grounds, sphericals = list(ground_parquets), list(spherical_parquets)
    if not grounds or len(grounds) != len(sphericals) or len(grounds) > 256:
        raise ValueError(
            f"{len(grounds)} ground files and {len(sphericals)} spherical Parquets; expected "
            "one of each per station of the plot, 1 to 256 stations, in station order"
        )
    labels = tuple(
        f"station {i} ({g}, {p})" for i, (g, p) in enumerate(zip(grounds, sphericals, strict=True))
    )
    counts = []
    for path in sphericals:
        try:
            counts.append(parquet_num_rows(path))
        except Exception as exc:
            raise FormatError(
                f"{path}: cannot read the spherical Parquet ({exc}); re-run the spherical rule."
            ) from exc
    n = _point_count(labeled_laz)
    if n != sum(counts):
        per = ", ".join(f"{c} in {p}" for c, p in zip(counts, sphericals, strict=True))
        raise FormatError(
            f"the plot's labelled scan {labeled_laz} has {n} points but its stations' "
            f"spherical Parquets {sum(counts)} ({per}); expected the stations' points "
            "concatenated in station order, every point of each. Re-run the reproject rule "
            "and the plot's concatenation."
        )
    scanners = np.array([scanner_position(p)[:2] for p in sphericals], dtype=np.float64)
    return _PlotStations(
        ends=np.cumsum(counts, dtype=np.int64), scanners_xy=scanners, labels=labels
    )


def _read_plot_ground(
    ground_parquets: Sequence[str | os.PathLike[str]], plot: _PlotStations
) -> tuple[np.ndarray, np.ndarray]:
    """The stations' ground flags and heights, concatenated in station order (each file
    checked to hold its station's points)."""
    from cubeseg.io.stores import read_ground

    ground, height = zip(
        *(
            read_ground(path, int(plot.ends[i]) - plot.start(i))
            for i, path in enumerate(ground_parquets)
        ),
        strict=True,
    )
    return np.concatenate(ground), np.concatenate(height)


def write_plot_inventory(
    labeled_laz: str | os.PathLike[str],
    ground_parquets: Sequence[str | os.PathLike[str]],
    spherical_parquets: Sequence[str | os.PathLike[str]],
    out_csv: str | os.PathLike[str],
    out_gpkg: str | os.PathLike[str] | None = None,
    *,
    layer: str = "trees",
    **settings: Any,
) -> dict[str, Any]:
    """Write the inventory of a plot of several registered stations as CSV (and GeoPackage).

    The plot's stem instances are measured from every station that saw them
    (:func:`tree_inventory` with ``stations``); the CSV and GeoPackage have the columns of
    :func:`write_inventory`'s (``docs/inventory.md``, "Plots of several stations").

    Parameters
    ----------
    labeled_laz
        The plot's labelled LAZ, in the plot's frame: the stations' points concatenated in
        station order (station 0's points first, each station's in its own order), with
        ``x, y, z``, ``stem_instance``, ``stem_prob`` and the extra dimension ``station``
        (uint8, each point's index in the station list).
    ground_parquets
        Station ``i``'s ground file, one row per point of that station in its order
        (``ground``, ``height_m``).
    spherical_parquets
        Station ``i``'s spherical Parquet: its number of points and, from its metadata, the
        scanner's position (:func:`scanner_position`), which must be in the plot's frame
        (the station's scan file registered into it).
    out_csv, out_gpkg, layer, **settings
        As for :func:`write_inventory`.

    Returns
    -------
    dict
        :func:`write_inventory`'s summary, and ``stations`` (their number) and
        ``trees_seen_by_several`` (rows whose points come from two stations or more).

    Raises
    ------
    FormatError
        The LAZ lacks ``stem_instance`` or ``station``; it does not hold as many points as
        the stations' spherical Parquets together; a ground file does not hold its
        station's points; or a point's ``station`` is not that of the files its row belongs
        to (the points are not in station order). The message names the files.
    ValueError
        Not one ground file and one spherical Parquet per station.

    Notes
    -----
    Memory: as :func:`write_inventory`, plus one byte per stem point (its station).
    """
    t0 = time.perf_counter()
    s = check_settings(settings)
    plot = _plot_stations(labeled_laz, ground_parquets, spherical_parquets)
    ground, height = _read_plot_ground(ground_parquets, plot)
    pts = _read_stem_points(labeled_laz, ground if s["local_ground"] else None, plot)
    del ground
    return _station_tables(
        pts, height, plot.scanners_xy, labeled_laz, (out_csv, out_gpkg, layer), s, t0
    )


def _station_tables(
    pts: _StemPoints,
    height: np.ndarray,
    scanners_xy: np.ndarray,
    labeled_laz: str | os.PathLike[str],
    outputs: tuple[Any, Any, str],
    s: dict[str, Any],
    t0: float,
) -> dict[str, Any]:
    """Measure the stems of a plot's or a merged cloud's points, each from its own
    station, write the tables (``outputs``: the CSV, the GeoPackage or None, the layer)
    and return the summary."""
    out_csv, out_gpkg, layer = outputs
    assert pts.station is not None
    df = tree_inventory(
        pts.xyz,
        height[pts.index],
        pts.instance,
        pts.prob,
        ground_xyz=pts.ground_xyz,
        stations=pts.station,
        scanners_xy=scanners_xy,
        **s,
    )
    crs = _write_tables(df, pts.header, out_csv, out_gpkg, layer)
    pairs = np.unique(np.column_stack([pts.instance, pts.station]), axis=0)
    _, per_tree = np.unique(pairs[:, 0], return_counts=True)
    summary = {
        "csv": str(out_csv),
        "gpkg": None if out_gpkg is None else str(out_gpkg),
        "rows": int(len(df)),
        "with_dbh": int(np.isfinite(df["dbh_m"]).sum()),
        "n_points": int(pts.n_points),
        "n_stem_points": int(len(pts.instance)),
        "n_ground_points": int(len(pts.ground_xyz)),
        "crs": None if crs is None else crs.epsg,
        "stations": len(scanners_xy),
        "trees_seen_by_several": int(np.count_nonzero(per_tree > 1)),
        "seconds": time.perf_counter() - t0,
    }
    log.info(
        "%s: %d trees (%d with a DBH, %d seen from several of its %d stations), %.1f s",
        labeled_laz,
        summary["rows"],
        summary["with_dbh"],
        summary["trees_seen_by_several"],
        summary["stations"],
        summary["seconds"],
    )
    return summary
