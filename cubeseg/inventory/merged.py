"""Tree inventory of a merged cloud labelled through virtual stations (``docs/plots.md``).

:func:`cubeseg.projection.merged.label_merged` writes one copy of the merged cloud's points,
each with the viewpoint it was assigned to (``station``: the nearest viewpoint that
labelled it directly). :func:`write_merged_inventory` measures each stem from those
viewpoints, as :func:`cubeseg.inventory.inventory.write_plot_inventory` measures a plot's
stem from its real stations:

```python
from cubeseg.inventory.merged import write_merged_inventory
summary = write_merged_inventory("merged.laz", "merged.ground.parquet",
                                 ["vp0.parquet", "vp1.parquet"], "merged.csv", "merged.gpkg")
```
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cubeseg.errors import FormatError
from cubeseg.inventory.inventory import (
    _read_stem_points,
    _same_scan_points,
    _station_tables,
    scanner_position,
)
from cubeseg.inventory.stem import check_settings

__all__ = ["write_merged_inventory"]


@dataclass(frozen=True)
class _MergedStations:
    """A merged cloud's virtual stations: one copy of the points, each with its viewpoint."""

    scanners_xy: np.ndarray  # (S, 2) float64 horizontal viewpoint positions
    sphericals: tuple[str, ...]

    def missing_station(self, path: str | os.PathLike[str], names: set[str]) -> FormatError:
        return FormatError(
            f"{path}: the labelled merged cloud has no station dimension (found "
            f"{', '.join(sorted(names))}); expected the file label_merged writes, with "
            "station (uint8, each point's viewpoint). Re-run the merged cloud's fusion."
        )

    def check_rows(self, station: np.ndarray, first_row: int, path: str | os.PathLike[str]) -> None:
        n = len(self.scanners_xy)
        bad = np.flatnonzero(station >= n)
        if bad.size:
            raise FormatError(
                f"{path}: point {first_row + int(bad[0])} has station "
                f"{int(station[bad[0]])}, but {n} viewpoints' spherical Parquets were given "
                f"({', '.join(self.sphericals)}); expected every viewpoint's, in the order "
                "label_merged was given them."
            )


def write_merged_inventory(
    labeled_laz: str | os.PathLike[str],
    ground_parquet: str | os.PathLike[str],
    spherical_parquets: Sequence[str | os.PathLike[str]],
    out_csv: str | os.PathLike[str],
    out_gpkg: str | os.PathLike[str] | None = None,
    *,
    layer: str = "trees",
    **settings: Any,
) -> dict[str, Any]:
    """Write the inventory of a merged cloud labelled through virtual stations.

    As :func:`cubeseg.inventory.inventory.write_plot_inventory`, for the layout of
    :func:`cubeseg.projection.merged.label_merged`: one copy of the points, each with the
    viewpoint it was assigned to (``station``), measured from that viewpoint.

    Parameters
    ----------
    labeled_laz
        The labelled merged cloud (``x, y, z``, ``stem_instance``, ``stem_prob``,
        ``station``).
    ground_parquet
        The merged cloud's ground file, one row per point in its order.
    spherical_parquets
        Viewpoint ``i``'s spherical Parquet (a scan of the merged cloud): its number of
        points, which must be the merged cloud's, and its position
        (:func:`cubeseg.inventory.inventory.scanner_position`).
    out_csv, out_gpkg, layer, **settings
        As for :func:`cubeseg.inventory.inventory.write_inventory`.

    Returns
    -------
    dict
        ``write_plot_inventory``'s summary (``stations``: the viewpoints).

    Raises
    ------
    FormatError
        The LAZ lacks ``stem_instance`` or ``station``, a point's ``station`` is not one
        of the viewpoints, or a file does not hold the merged cloud's number of points.
    ValueError
        No spherical Parquet, or more than 255.

    Notes
    -----
    Memory: as ``write_plot_inventory``: the stem points (about 40 bytes each), the
    ground file's flags and heights (5 bytes per point) and one LAZ chunk.
    """
    from cubeseg.io.stores import read_ground

    t0 = time.perf_counter()
    s = check_settings(settings)
    paths = [str(p) for p in spherical_parquets]
    if not 1 <= len(paths) <= 255:
        raise ValueError(f"{len(paths)} spherical Parquets; expected one per viewpoint, 1 to 255")
    n = max(_same_scan_points(labeled_laz, p) for p in paths)  # each checked
    views = _MergedStations(
        np.array([scanner_position(p)[:2] for p in paths], dtype=np.float64), tuple(paths)
    )
    ground, height = read_ground(ground_parquet, n)
    pts = _read_stem_points(labeled_laz, ground if s["local_ground"] else None, views)
    del ground
    return _station_tables(
        pts, height, views.scanners_xy, labeled_laz, (out_csv, out_gpkg, layer), s, t0
    )
