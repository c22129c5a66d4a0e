"""The LAZ of a plot of several stations: the stations' labelled scans in one file.

:func:`read_station_columns` reads what the fusion needs of one station's labelled LAZ (x, y,
z as float64 and named dimensions). :func:`write_plot_las` writes the plot's labelled LAZ:
every point and every field of every station, in station order (station 0's points first, in
their own order, then station 1's, ...), with the plot's label columns replacing the
stations' and the extra dimension :data:`STATION_DIMENSION` (uint8, the station's index in
the plot's station list). See docs/plots.md.
"""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import laspy
import numpy as np

from cubeseg.errors import FormatError, ScanReadError
from cubeseg.io.files import atomic_output
from cubeseg.io.lasout import (
    NEW_DIMENSIONS,
    SOURCE_CLASSIFICATION,
    _las_writer,
    _params,
    _set_stats,
    _stem_class,
    check_las_classes,
    class_codes,
)

__all__ = [
    "STATION_DIMENSION",
    "check_merged_cloud",
    "check_stations_overlap",
    "read_station_columns",
    "station_point_counts",
    "write_plot_las",
]

#: The extra dimension of a plot's LAZ naming each point's station (its index in the plot's
#: station list; the names are in the LAZ's ``cubeseg_stations`` VLR and docs/plots.md).
STATION_DIMENSION = "station"
_STATION_DESCRIPTION = NEW_DIMENSIONS[STATION_DIMENSION][1]
#: User id and record id of the VLR holding the plot's station names (JSON list).
STATIONS_VLR = ("cubeseg", 2801)
_CHUNK = 1_000_000


def _open(path: str | os.PathLike[str], **kw: Any) -> laspy.LasReader:
    try:
        return laspy.open(str(path), **kw)
    except Exception as exc:
        raise ScanReadError(
            f"{path}: cannot open the station's labelled scan ({exc}); re-run the reproject "
            "rule for that station."
        ) from exc


def station_point_counts(paths: Sequence[str | os.PathLike[str]]) -> list[int]:
    """The number of points of each station's labelled LAZ, from its header."""
    counts = []
    for p in paths:
        with _open(p) as reader:
            counts.append(int(reader.header.point_count))
    return counts


def read_station_columns(
    path: str | os.PathLike[str],
    names: Sequence[str],
    chunk_size: int = _CHUNK,
    *,
    xyz: bool = True,
    out: Mapping[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """``xyz`` ((N, 3) float64, scaled) and the named dimensions of a labelled LAZ.

    ``xyz`` False: the named dimensions only (a LAZ 1.4 file's z layer is then not
    decompressed). ``out``: arrays to fill instead of new ones (``"xyz"`` and those of
    ``names``, each of the file's N rows, e.g. a plot's slices of its whole-plot arrays;
    values are cast to their dtypes); they are returned."""
    kw: dict[str, Any] = {}
    if not xyz:
        kw["decompression_selection"] = (
            laspy.DecompressionSelection.XY_RETURNS_CHANNEL
            | laspy.DecompressionSelection.ALL_EXTRA_BYTES
        )
    with _open(path, **kw) as reader:
        have = set(reader.header.point_format.dimension_names)
        n = int(reader.header.point_count)
        missing = [m for m in names if m not in have]
        if missing:
            raise FormatError(
                f"{path}: no dimension {', '.join(missing)} (found {', '.join(sorted(have))}); "
                "expected a labelled scan written by the reproject rule. Re-run it."
            )
        cols = _columns(reader.header, names, n, xyz, out)
        coords = cols.pop("xyz", None)
        done = 0
        try:
            for chunk in reader.chunk_iterator(int(chunk_size)):
                m = len(chunk)
                for i, c in enumerate("xyz" if coords is not None else ""):
                    coords[done : done + m, i] = np.asarray(getattr(chunk, c), np.float64)  # type: ignore[index]
                for name in names:
                    cols[name][done : done + m] = np.asarray(chunk[name])
                done += m
        except (laspy.errors.LaspyException, ValueError, OSError) as exc:
            raise ScanReadError(
                f"{path}: reading the labelled scan failed ({exc}); the file may be truncated. "
                "Delete it and re-run the reproject rule."
            ) from exc
    if done != n:
        raise ScanReadError(f"{path}: header says {n} points but {done} could be read.")
    if coords is not None:
        cols["xyz"] = coords
    return cols


def _columns(
    header: laspy.LasHeader,
    names: Sequence[str],
    n: int,
    xyz: bool,
    out: Mapping[str, np.ndarray] | None,
) -> dict[str, np.ndarray]:
    """The arrays :func:`read_station_columns` fills: ``out``'s (checked to hold ``n``
    rows), or new ones of the dimensions' dtypes."""
    fmt = header.point_format
    want = {m: ((n,), fmt.dimension_by_name(m).dtype) for m in names}
    if xyz:
        want["xyz"] = ((n, 3), np.dtype(np.float64))
    if out is None:
        return {m: np.empty(shape, dtype=dtype) for m, (shape, dtype) in want.items()}
    bad = [m for m, (shape, _) in want.items() if m not in out or out[m].shape != shape]
    if bad:
        raise ValueError(
            f"read_station_columns: out has no array of shape {[want[m][0] for m in bad]} for "
            f"{bad} ({n} points)"
        )
    return {m: out[m] for m in want}


def _refuse_station(path: str | os.PathLike[str], dims: Sequence[str], where: str) -> None:
    if STATION_DIMENSION.lower() in {d.lower() for d in dims}:
        raise FormatError(
            f"{path}: the scan already has a dimension {STATION_DIMENSION!r}; cubeseg "
            f"does not overwrite a user's field. Rename it in {where}."
        )


def check_merged_cloud(path: str | os.PathLike[str]) -> None:
    """FormatError when a merged cloud already has the :data:`STATION_DIMENSION` that its
    labelled LAZ adds (compared case-insensitively; header only)."""
    with _open(path) as reader:
        dims = list(reader.header.point_format.dimension_names)
    _refuse_station(path, dims, "a copy of the merged cloud (e.g. with laspy or PDAL)")


def _plot_header(
    paths: Sequence[str | os.PathLike[str]],
    stations: Sequence[str],
    columns: Mapping[str, np.ndarray],
    station_dimension: bool = True,
) -> laspy.LasHeader:
    """Station 0's header with the station dimension, the ``columns`` the stations lack
    and the station names' VLR; every station must have the same point format and
    dimensions."""
    with _open(paths[0]) as reader:
        first = copy.deepcopy(reader.header)
    dims = list(first.point_format.dimension_names)
    if station_dimension:
        _refuse_station(paths[0], dims, "the station's scan")
    for p in paths[1:]:
        with _open(p) as reader:
            h = reader.header
            if (
                h.point_format.id != first.point_format.id
                or list(h.point_format.dimension_names) != dims
            ):
                raise FormatError(
                    f"stations {paths[0]} and {p}: point format {first.point_format.id} with "
                    f"dimensions {dims} against {h.point_format.id} with "
                    f"{list(h.point_format.dimension_names)}; the stations of one plot must "
                    "share a point format and fields. Convert the scans to one format."
                )
    new = copy.deepcopy(first)
    added = [_params(name, np.asarray(arr).dtype) for name, arr in columns.items()
             if name not in dims]  # fmt: skip
    if station_dimension:
        added.append(
            laspy.ExtraBytesParams(STATION_DIMENSION, np.uint8, description=_STATION_DESCRIPTION)
        )
    if added:
        new.add_extra_dims(added)
    if not station_dimension:
        return new
    new.vlrs.append(
        laspy.VLR(
            STATIONS_VLR[0], STATIONS_VLR[1], "cubeseg plot stations",
            json.dumps(list(stations)).encode(),
        )
    )  # fmt: skip
    return new


def write_plot_las(
    station_paths: Sequence[str | os.PathLike[str]],
    out_path: str | os.PathLike[str],
    columns: Mapping[str, np.ndarray],
    stations: Sequence[str],
    *,
    las_classes: Mapping[str, Any] | None = None,
    ground: np.ndarray | None = None,
    chunk_size: int = _CHUNK,
    station_dimension: bool = True,
) -> int:
    """Write the plot's LAZ: the stations' points and fields, ``columns`` replacing theirs.

    Parameters
    ----------
    station_paths
        The stations' labelled LAZ, in station order.
    out_path
        The plot's LAZ (written atomically).
    columns
        Name -> (N,) array over the plot's points in station order (N the stations' total):
        dimensions the stations have (``stem_prob``, ``stem_label``, ``stem_instance`` of
        their labelled LAZ) are replaced, with the stations' dtypes; the others are added as
        extra dimensions (``no_data`` NaN for floats, as the reproject rule adds them).
    stations
        The stations' names, written in the LAZ's VLR ``cubeseg``/2801 as a JSON list.
    las_classes, ground
        As :func:`cubeseg.io.lasout.write_labeled_las`: enabled, ``classification`` is
        rewritten from ``columns["stem_label"]`` and ``ground``; the stations'
        ``source_classification`` is copied as it is, or, for stations without one (a raw
        scan), added with their ``classification``.
    station_dimension
        False writes no ``station`` dimension nor the stations' VLR: a merged cloud, as a
        user would hand it over (the workflow's merged twin of a plot).

    Returns the number of points written.
    """
    header = _plot_header(station_paths, stations, columns, station_dimension)
    n_total = sum(station_point_counts(station_paths))
    for name, arr in columns.items():
        if len(arr) != n_total:
            raise ValueError(f"column {name} has {len(arr)} values for {n_total} points")
    classes = check_las_classes(las_classes)
    codes = None
    keep_source = classes is not None and SOURCE_CLASSIFICATION not in (
        header.point_format.dimension_names
    )
    if keep_source:  # the stations' own classes, kept as the reproject rule keeps them
        header.add_extra_dims([_params(SOURCE_CLASSIFICATION, np.dtype(np.uint8))])
    if classes is not None:
        codes = class_codes(
            columns["stem_label"], ground, _stem_class(classes, header.point_format.id)
        )
    with atomic_output(out_path) as tmp, open(tmp, "wb") as fh:
        writer = _las_writer(fh, header, Path(out_path).suffix.lower() == ".laz")
        done = 0
        for s, path in enumerate(station_paths):
            done = _copy_station(
                writer, header, path, s if station_dimension else None, columns, codes, done,
                chunk_size,
            )  # fmt: skip
        _finish_stats(writer.header, columns)
        writer.close()
    return done


def _copy_station(
    writer: Any,
    header: laspy.LasHeader,
    path: str | os.PathLike[str],
    station: int | None,
    columns: Mapping[str, np.ndarray],
    codes: np.ndarray | None,
    done: int,
    chunk_size: int,
) -> int:
    """Append one station's records to the plot's writer; returns the points written."""
    fmt = header.point_format
    with _open(path) as reader:
        names = set(fmt.dimension_names) - set(reader.header.point_format.dimension_names)
        same_grid = np.allclose(reader.header.scales, header.scales) and np.allclose(
            reader.header.offsets, header.offsets
        )
        for chunk in reader.chunk_iterator(int(chunk_size)):
            m = len(chunk)
            rec = laspy.ScaleAwarePointRecord.zeros(m, point_format=fmt, scales=header.scales,
                                                    offsets=header.offsets)  # fmt: skip
            for name in chunk.array.dtype.names:
                rec.array[name] = chunk.array[name]
            if not same_grid:  # another station's coordinate grid: the same metres in ours
                rec.x, rec.y, rec.z = np.asarray(chunk.x), np.asarray(chunk.y), np.asarray(chunk.z)
            for name, arr in columns.items():
                rec[name] = arr[done : done + m]
            if codes is not None:
                if SOURCE_CLASSIFICATION in names:
                    rec[SOURCE_CLASSIFICATION] = np.asarray(chunk["classification"], np.uint8)
                rec["classification"] = codes[done : done + m]
            if station is not None:
                rec[STATION_DIMENSION] = np.full(m, station, dtype=np.uint8)
            writer.write_points(rec)
            done += m
    return done


def _finish_stats(header: laspy.LasHeader, columns: Mapping[str, np.ndarray]) -> None:
    """Exact min/max of the replaced columns in their Extra Bytes descriptors."""
    vlr = header.vlrs.get("ExtraBytesVlr")
    if not vlr:
        return
    for struct in vlr[0].extra_bytes_structs:
        name = struct.name.rstrip(b"\0").decode()
        if name in columns:
            _set_stats(struct, np.asarray(columns[name]))


def check_stations_overlap(
    plot: str, stations: Sequence[str], paths: Sequence[str | os.PathLike[str]]
) -> None:
    """ConfigError when a station's LAS/LAZ, by its header's x, y bounds, overlaps no other
    station of the plot: scans that share no ground cannot be one plot (a wrong file, or
    scans not registered into one frame). Read from the headers only; files that do not
    exist yet (or are not LAS/LAZ) are left to their own jobs."""
    from cubeseg.errors import ConfigError

    boxes: dict[str, tuple[float, float, float, float]] = {}
    for name, path in zip(stations, paths, strict=True):
        if Path(path).suffix.lower() not in (".las", ".laz") or not Path(path).exists():
            continue
        with _open(path) as reader:
            lo, hi = reader.header.mins, reader.header.maxs
        boxes[name] = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    if len(boxes) < 2:
        return
    for name, (x0, y0, x1, y1) in boxes.items():
        if not any(
            x0 <= b[2] and b[0] <= x1 and y0 <= b[3] and b[1] <= y1
            for other, b in boxes.items()
            if other != name
        ):
            raise ConfigError(
                f"plots.{plot}: station {name!r} ({paths[list(stations).index(name)]}) spans "
                f"x {x0:.1f}..{x1:.1f}, y {y0:.1f}..{y1:.1f} and overlaps no other station of "
                "the plot; its scans must be registered into one plot frame (check the file "
                "and its registration) or belong to another plot"
            )
