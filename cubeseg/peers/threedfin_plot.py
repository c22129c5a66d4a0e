"""3DFin on a plot of several stations: the merged plot cloud, its usual input (rule
``threedfin_plot``, docs/threedfin.md and docs/plots.md)."""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cubeseg.errors import ConfigError
from cubeseg.io.lasplot import write_plot_las
from cubeseg.peers.threedfin import (
    _read_points,
    _write_csv,
    run_summary,
    run_threedfin,
    scanner_to_file_frame,
    threedfin_point_labels,
    threedfin_tree_table,
)

__all__ = ["label_plot_threedfin"]

log = logging.getLogger(__name__)


def _merged_cloud(
    sphericals: Sequence[str | os.PathLike[str]],
) -> tuple[np.ndarray, np.ndarray]:
    """Every station's points in the plot frame (the stations' files' coordinates), in
    station order, and their valid flags."""
    parts, valids = [], []
    for path in sphericals:
        xyz, valid, frame = _read_points(path)
        parts.append(scanner_to_file_frame(xyz, **frame))
        valids.append(valid)
    return np.concatenate(parts), np.concatenate(valids)


def _station_grounds(
    grounds: Sequence[str | os.PathLike[str]], sphericals: Sequence[str | os.PathLike[str]]
) -> np.ndarray:
    """The stations' ground flags, in station order (each checked against its station's
    number of points)."""
    from cubeseg.io.stores import open_spherical, read_ground

    return np.concatenate(
        [
            read_ground(g, open_spherical(sph, columns=()).n_points)[0]
            for g, sph in zip(grounds, sphericals, strict=True)
        ]
    )


def label_plot_threedfin(
    stations: Sequence[str],
    scans: Sequence[str | os.PathLike[str]],
    sphericals: Sequence[str | os.PathLike[str]],
    out_laz: str | os.PathLike[str],
    out_inventory: str | os.PathLike[str],
    *,
    python: str | os.PathLike[str],
    threads: int | None = None,
    las_classes: Mapping[str, Any] | None = None,
    grounds: Sequence[str | os.PathLike[str]] | None = None,
) -> dict[str, Any]:
    """Run 3DFin once on the merged cloud of a plot's stations; write the plot's LAZ and
    tree table as :func:`cubeseg.peers.threedfin.label_scan_threedfin` does for a scan.

    Parameters
    ----------
    stations
        The stations' names, in the plot's order.
    scans
        Each station's source scan (LAS/LAZ, in the plot frame): its points and fields are
        copied to ``out_laz`` in station order, with the ``station`` dimension
        (:func:`cubeseg.io.lasplot.write_plot_las`).
    sphericals
        Each station's spherical Parquet: the valid points, moved back into the plot frame
        (:func:`cubeseg.peers.threedfin.scanner_to_file_frame`), are what 3DFin gets.
    out_laz, out_inventory
        ``results/labeled/3dfin/{plot}.laz`` and ``results/inventory/3dfin/{plot}.csv``.
    python, threads, las_classes
        As for a scan.
    grounds
        Each station's ground file (class 2 under ``las_classes``), or None.
    """
    bad = [str(s) for s in scans if Path(s).suffix.lower() not in (".las", ".laz")]
    if bad:
        raise ConfigError(
            f"3DFin on a plot copies its stations' LAS/LAZ files; {', '.join(bad)} are not: "
            "convert them to LAZ, or disable peers.threedfin for plots."
        )
    xyz, valid = _merged_cloud(sphericals)
    n = len(valid)
    rows = np.flatnonzero(valid & np.isfinite(xyz).all(axis=1))
    result = run_threedfin(xyz[rows], python, threads=threads)
    if result.info.get("status") != "ok":
        log.warning("3DFin found no tree in the plot: %s", result.info.get("reason"))
    stem_label, stem_instance, z0 = threedfin_point_labels(result, n, rows)
    stem = np.flatnonzero(stem_label)
    table = threedfin_tree_table(result, xyz[stem], stem_instance[stem], z0[stem])
    del xyz
    stem_prob = stem_label.astype(np.float32)
    stem_prob[~valid] = np.nan
    ground = None
    if grounds is not None and las_classes is not None:
        ground = _station_grounds(grounds, sphericals)
    cols = {"stem_prob": stem_prob, "stem_label": stem_label, "stem_instance": stem_instance,
            "threedfin_z0": z0}  # fmt: skip
    write_plot_las(scans, out_laz, cols, stations, las_classes=las_classes, ground=ground)
    _write_csv(table, out_inventory)
    summary = run_summary(n, rows, stem, table, result.info)
    log.info(
        "3DFin on the plot %s: %d of %d points given, %d stem points, %d trees (%d with a "
        "DBH), %.1f s in the peer",
        Path(out_laz).stem, summary["n_given"], n, summary["n_stem"], summary["n_trees"],
        summary["n_dbh"], float(result.info.get("seconds") or 0.0),
    )  # fmt: skip
    return summary
