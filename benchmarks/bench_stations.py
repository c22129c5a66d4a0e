"""Time of the 3D refinement on one plot cloud with one station and with five.

A plot of the synthetic forest (one seed) is scanned from five stations
(:func:`cubeseg.synthetic.scan_synthetic` with ``station_xy_m``), each scan is moved from
its scanner frame into the scene frame (the summary's ``scanner_origin_scene`` and
``heading_deg``), cropped to ``--crop`` m around the plot centre and concatenated with the
station of each point. The labels are the network's kind of labels made from the truth:
the stem points (``gt_label == 1``) below 45 degrees of elevation from their station, of
which ``--dropout`` are dropped at random, plus ``--false`` of the other points at random;
heights are above the scene's terrain. The cloud is cached (``--cache``).

Then, in one run, best of ``--repeat`` of :func:`cubeseg.pointcloud.refine.refine_stems`
with its defaults on:

* ``one scan``: the first station's points alone, from its origin;
* ``1 station``: the whole cloud from the first station's origin (the single-scanner
  code on the same points: the same work, the wrong geometry);
* ``5 stations``: the whole cloud with :class:`cubeseg.pointcloud.sight.Stations`.

Printed per case: wall seconds, the seconds in building the line-of-sight indices and in
the line-of-sight tests, peak traced memory of one more call (``tracemalloc``: numpy's
arrays), and the counts of the two line-of-sight tests.

Usage::

    .venv/bin/python benchmarks/bench_stations.py --step 0.2 --cache /tmp/plot5.npz
"""

from __future__ import annotations

import argparse
import functools
import time
import tracemalloc
from pathlib import Path

import numpy as np

from cubeseg import kernels
from cubeseg.errors import ConfigError
from cubeseg.pointcloud import sight
from cubeseg.pointcloud.refine import Stations, refine_stems

#: Where the five stations stand (scene frame, m), moved by up to a metre when one would
#: stand next to a stem.
STATIONS_XY = [(0.0, 0.0), (12.0, 0.0), (-12.0, 0.0), (0.0, 12.0), (0.0, -12.0)]


def _scan(seed: int, step: float, xy: tuple[float, float], threads: int) -> dict:
    from cubeseg.synthetic import scan_synthetic

    for dx, dy in [(0, 0), (1, 0), (0, 1), (-1, 0), (0, -1), (1, 1), (-1, -1)]:
        try:
            return scan_synthetic(seed=seed, angular_step_deg=step, camera_shots=0,
                                  station_xy_m=(xy[0] + dx, xy[1] + dy), threads=threads)  # fmt: skip
        except ConfigError as e:
            print(f"  station {xy}: {e}")
    raise SystemExit(f"no free ground near station {xy}")


def _to_scene(scan: dict) -> tuple[np.ndarray, np.ndarray]:
    """The scan's points in the scene frame, and its origin there."""
    origin = np.asarray(scan["summary"]["scanner_origin_scene"], dtype=np.float64)
    h = np.radians(scan["summary"]["heading_deg"])
    rot = np.array([[np.cos(h), np.sin(h)], [-np.sin(h), np.cos(h)]])  # scene -> scanner
    xy = np.column_stack([scan["x"], scan["y"]]) @ rot + origin[:2]
    return np.column_stack([xy, scan["z"] + origin[2]]), origin


def _labels(xyz, gt, origin, rng, dropout, false):
    rel = xyz - origin
    low = np.arctan2(rel[:, 2], np.hypot(rel[:, 0], rel[:, 1])) < np.radians(45.0)
    stem = (gt == 1) & low & (rng.random(gt.size) >= dropout)
    return (stem | ((gt != 1) & (rng.random(gt.size) < false))).astype(np.uint8)


def build_plot(args: argparse.Namespace) -> dict[str, np.ndarray]:
    """The five-station plot cloud (``xyz, label, height, station, origins``)."""
    from cubeseg.synthetic.scanner import ScanSettings
    from cubeseg.synthetic.scene import make_scene, terrain_height

    scene = make_scene(args.seed, ScanSettings(seed=args.seed).scene)
    rng = np.random.default_rng(args.seed)
    parts: dict[str, list[np.ndarray]] = {"xyz": [], "label": [], "station": [], "tree": []}
    origins = []
    for s, xy in enumerate(STATIONS_XY):
        t = time.perf_counter()
        scan = _scan(args.seed, args.step, xy, args.threads)
        xyz, origin = _to_scene(scan)
        keep = np.hypot(xyz[:, 0], xyz[:, 1]) <= args.crop
        xyz, gt, tree = xyz[keep], scan["gt_label"][keep], scan["tree_id"][keep]
        parts["xyz"].append(xyz)
        parts["label"].append(_labels(xyz, gt, origin, rng, args.dropout, args.false))
        parts["station"].append(np.full(xyz.shape[0], s, np.uint8))
        parts["tree"].append(np.where(gt == 1, tree, 0))
        origins.append(origin)
        print(f"  station {s} at {np.round(origin, 2).tolist()}: {xyz.shape[0]:,} points in "
              f"{args.crop} m ({time.perf_counter() - t:.0f} s)")  # fmt: skip
    out = {k: np.concatenate(v) for k, v in parts.items()}
    out["origins"] = np.array(origins)
    xyz = out["xyz"]
    out["height"] = (xyz[:, 2] - terrain_height(scene, xyz[:, 0], xyz[:, 1])).astype(np.float32)
    return out


def _timed(owner, name: str, spent: dict[str, float], label: str) -> None:
    f = getattr(owner, name)

    @functools.wraps(f)
    def g(*a, **k):
        t = time.perf_counter()
        try:
            return f(*a, **k)
        finally:
            spent[label] = spent.get(label, 0.0) + time.perf_counter() - t

    setattr(owner, name, g)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--step", type=float, default=0.2, help="angular step of the scans (deg)")
    ap.add_argument("--crop", type=float, default=25.0, help="plot radius kept (m)")
    ap.add_argument("--dropout", type=float, default=0.2)
    ap.add_argument("--false", type=float, default=0.01)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--cache", type=Path, help="npz of the plot cloud (made when missing)")
    args = ap.parse_args()
    kernels.set_num_threads(args.threads)
    if args.cache is not None and args.cache.exists():
        plot = dict(np.load(args.cache))
    else:
        plot = build_plot(args)
        if args.cache is not None:
            np.savez(args.cache, **plot)
    xyz, label, height, station = plot["xyz"], plot["label"], plot["height"], plot["station"]
    origins = plot["origins"]
    trees = np.unique(plot["tree"][plot["tree"] > 0]).size
    print(f"plot: {xyz.shape[0]:,} points, {int(label.sum()):,} labelled stem, {trees} trees "
          f"with stem points, {origins.shape[0]} stations; {args.threads} threads")  # fmt: skip
    first = station == 0
    one = xyz[first], label[first], height[first]  # copied here, not in the timed calls
    cases = {
        "one scan": lambda: refine_stems(one[0], one[1], height_m=one[2], origin=origins[0]),
        "1 station": lambda: refine_stems(xyz, label, height_m=height, origin=origins[0]),
        "5 stations": lambda: refine_stems(
            xyz, label, height_m=height, stations=Stations(origins=origins, index=station)
        ),
    }
    spent: dict[str, float] = {}
    _timed(sight._SightIndex, "build", spent, "index")
    _timed(sight, "line_of_sight", spent, "sight")
    print(f"{'case':<12}{'points':>11}{'seconds':>9}{'index s':>9}{'tests s':>9}{'peak MB':>9}"
          "  kept  kept_occluded  rejected_open_top")  # fmt: skip
    for name, call in cases.items():
        best = None
        for _ in range(args.repeat):
            spent.clear()
            t = time.perf_counter()
            _, _, counts = call()
            wall = time.perf_counter() - t
            if best is None or wall < best[0]:
                best = (wall, spent.get("index", 0.0), spent.get("sight", 0.0))
        tracemalloc.start()
        call()
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
        n = one[0].shape[0] if name == "one scan" else xyz.shape[0]
        print(f"{name:<12}{n:>11,}{best[0]:>9.2f}{best[1]:>9.2f}{best[2]:>9.2f}{peak:>9.0f}"
              f"  {counts['kept']:>4}  {counts['kept_occluded']:>13}  "
              f"{counts['rejected_open_top']:>17}")  # fmt: skip


if __name__ == "__main__":
    main()
