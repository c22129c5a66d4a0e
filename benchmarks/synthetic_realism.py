"""How hard and how scan-like the synthetic scans are: the figures of docs/synthetic.md.

For each synthetic LAZ (with ``gt_label``), printed:

* ``band``: share of the scanner's rays between -5 and +3 deg of elevation that returned
  a point (an empty band above the far ground means the forest ended too early);
* ``hist_isect``: 3D RGB histogram intersection (8 bins per channel) between stem points
  and ground points (1: identical colour distributions, 0: disjoint);
* ``centroid_f1``: stem F1 of a nearest-centroid colour rule (stem mean vs the rest);
* ``trees`` / ``within_15m``: from the ``{scan}.trees.csv`` next to the LAZ, if present.

Usage::

    python benchmarks/synthetic_realism.py results/scans/plot1.laz results/scans/plot2.laz
    python benchmarks/synthetic_realism.py --step 0.04 --fov -40 60 scan.laz
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import laspy
import numpy as np


def hist_intersection(a: np.ndarray, b: np.ndarray, bins: int = 8) -> float:
    """Intersection of the normalised 3D histograms of two (N, 3) 16-bit RGB arrays."""
    edges = [np.linspace(0, 65536, bins + 1)] * 3
    ha, _ = np.histogramdd(a, bins=edges)
    hb, _ = np.histogramdd(b, bins=edges)
    return float(np.minimum(ha / ha.sum(), hb / hb.sum()).sum())


def measure(path: Path, step: float, fov: tuple[float, float]) -> dict:
    las = laspy.read(path)
    x, y, z = (np.asarray(v, dtype=np.float64) for v in (las.x, las.y, las.z))
    rgb = np.column_stack([las.red, las.green, las.blue]).astype(np.float64)
    stem = np.asarray(las.gt_label) == 1
    ground = np.asarray(las.classification) == 2
    r = np.sqrt(x * x + y * y + z * z)
    el = np.degrees(np.arcsin(z / np.maximum(r, 1e-12)))
    n_cols = round(360.0 / step)
    rows = fov[0] + (np.arange(round((fov[1] - fov[0]) / step)) + 0.5) * step
    n_band_rays = np.count_nonzero((rows >= -5) & (rows <= 3)) * n_cols
    band = np.count_nonzero((el >= -5) & (el <= 3)) / max(n_band_rays, 1)
    cs, co = rgb[stem].mean(0), rgb[~stem].mean(0)
    pred = np.linalg.norm(rgb - cs, axis=1) < np.linalg.norm(rgb - co, axis=1)
    tp = np.count_nonzero(pred & stem)
    f1 = 2 * tp / max(pred.sum() + stem.sum(), 1)
    out = {
        "scan": path.stem,
        "points": int(x.size),
        "band": float(band),
        "hist_isect": hist_intersection(rgb[stem], rgb[ground]),
        "centroid_f1": float(f1),
    }
    trees_csv = path.with_suffix(".trees.csv")
    if trees_csv.exists():
        with open(trees_csv) as fh:
            d = [float(row["distance_m"]) for row in csv.DictReader(fh)]
        out["trees"] = len(d)
        out["within_15m"] = int(sum(v <= 15.0 for v in d))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("laz", nargs="+", type=Path)
    ap.add_argument("--step", type=float, default=0.1, help="angular step of the scans (deg)")
    ap.add_argument("--fov", type=float, nargs=2, default=(-40.0, 60.0), help="vertical FOV")
    args = ap.parse_args()
    print(f"{'scan':<10}{'points':>11}{'band':>7}{'hist_isect':>12}{'centroid_f1':>13}"
          f"{'trees':>7}{'within_15m':>12}")  # fmt: skip
    for p in args.laz:
        m = measure(p, args.step, tuple(args.fov))
        print(
            f"{m['scan']:<10}{m['points']:>11,}{m['band']:>7.3f}{m['hist_isect']:>12.3f}"
            f"{m['centroid_f1']:>13.3f}{m.get('trees', ''):>7}{m.get('within_15m', ''):>12}"
        )


if __name__ == "__main__":
    main()
