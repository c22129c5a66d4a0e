"""DBH and position errors of stems seen from 1, 2 and 4 registered stations.

The stems of ``tests/inventory_helpers.py`` (:func:`station_plot`: 20 vertical stems of
0.1-0.6 m DBH within 4 m of the centre of a 14 m square with a station at each corner, rays
every 0.2 degrees, 4 mm range noise, heights 0.5-3 m, each station's points moved by its
registration error) are measured by :func:`cubeseg.inventory.inventory.tree_inventory` with
each point's station, from the first 1, 2 (opposite corners) and 4 stations. Printed: one
Markdown row per (visibility, stations) over ``--plots`` plots: the share of stems with a
DBH, the DBH RMSE, bias and largest error, and the position RMSE of the stems with a DBH
(cm), and the DBH RMSE over the stems that station 0 alone measures (the same stems in
every row of a visibility, for a like-for-like comparison). ``hidden`` is the share of a
station's views of a stem cut to a sliver (the last 15 % of its width beside an occluder).

Usage::

    .venv/bin/python benchmarks/bench_inventory_stations.py
    .venv/bin/python benchmarks/bench_inventory_stations.py --plots 3 --shift-mm 0
    .venv/bin/python benchmarks/bench_inventory_stations.py --ellipticity 0.05 --hidden 0 0.3

``--ellipticity e`` gives the stems elliptic cross-sections (axes ``(1 +- e/2)`` times the
DBH, turned at random).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from inventory_helpers import SQUARE_STATIONS, station_plot  # noqa: E402

from cubeseg.inventory.inventory import tree_inventory  # noqa: E402


def _row(
    hidden: float, n_stations: int, args: argparse.Namespace, one: dict[int, np.ndarray]
) -> str:
    """One table row; ``one`` holds station 0's stems with a DBH per seed (filled by the
    one-station row)."""
    d_err, p_err, d_one, n_has, n_all = [], [], [], 0, 0
    t0 = time.perf_counter()
    for seed in range(args.plots):
        plot = station_plot(
            np.random.default_rng(seed),
            SQUARE_STATIONS[:n_stations],
            hidden=hidden,
            registration=(args.shift_mm / 1000, args.turn_deg),
            ellipticity=args.ellipticity,
        )
        table = tree_inventory(
            plot.xyz, plot.height, plot.instance, stations=plot.station,
            scanners_xy=plot.scanners_xy, method=args.method,
        )  # fmt: skip
        t = table.set_index("tree_id").reindex(np.arange(1, len(plot.dbh) + 1))
        has = np.isfinite(t["dbh_m"].to_numpy())
        one.setdefault(seed, has)
        d_one.append(t["dbh_m"].to_numpy()[one[seed]] - plot.dbh[one[seed]])
        d_err.append(t["dbh_m"].to_numpy()[has] - plot.dbh[has])
        p_err.append(np.hypot(*(t[["x", "y"]].to_numpy()[has] - plot.centres[has]).T))
        n_has, n_all = n_has + int(has.sum()), n_all + len(has)
    d, p, d1 = (100 * np.concatenate(v) for v in (d_err, p_err, d_one))
    return (
        f"| {hidden:.1f} | {n_stations} | {n_has}/{n_all} ({n_has / n_all:.3f}) | "
        f"{np.sqrt(np.mean(d**2)):.3f} | {d.mean():+.3f} | {np.abs(d).max():.2f} | "
        f"{np.sqrt(np.mean(p**2)):.3f} | {np.sqrt(np.nanmean(d1**2)):.3f} | "
        f"{time.perf_counter() - t0:.1f} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--plots", type=int, default=5, help="plots of 20 stems (seeds 0..)")
    ap.add_argument("--shift-mm", type=float, default=3.0, help="registration shift (mm)")
    ap.add_argument("--turn-deg", type=float, default=0.003, help="registration turn (deg)")
    ap.add_argument("--hidden", type=float, nargs="+", default=[0.0, 0.3])
    ap.add_argument("--method", default="cylinder", choices=["cylinder", "circle"])
    ap.add_argument(
        "--ellipticity", type=float, default=0.0, help="stem axes (1 +- e/2) x DBH (0: circles)"
    )
    args = ap.parse_args()
    print(
        f"registration {args.shift_mm} mm, {args.turn_deg} deg per station; "
        f"{args.plots} plots of 20 stems, ellipticity {args.ellipticity}; method {args.method}\n"
    )
    print(
        "| hidden | stations | with DBH | DBH RMSE (cm) | bias (cm) | largest (cm) | "
        "position RMSE (cm) | DBH RMSE, station 0's stems (cm) | seconds |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for hidden in args.hidden:
        one: dict[int, np.ndarray] = {}
        for n in (1, 2, 4):
            print(_row(hidden, n, args, one), flush=True)


if __name__ == "__main__":
    main()
