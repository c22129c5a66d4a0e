"""How much of a merged cloud virtual stations label directly, and how to fuse them.

A merged cloud is made from a synthetic plot scanned from five registered stations
(:func:`cubeseg.synthetic.write_synthetic_scan`, ``frame="plot"``, seed ``--seed``, at
``(0, 0), (10, 0), (0, 10), (-10, 0), (0, -10)`` m, ``--step`` degrees), their points
concatenated (their origins forgotten) and cropped to ``--crop`` m around the plot centre,
as one hands a plot to 3DFin or FSCT. The cloud is cached (``--cache``).

For each number of viewpoints of ``--counts``
(:func:`cubeseg.projection.viewpoints.choose_viewpoints` with its defaults), every
viewpoint projects all the merged points onto its cube faces of ``--face-size`` pixels
(:func:`cubeseg.projection.raster.project_to_faces`, yaw 0) with a z-buffer
(:class:`cubeseg.projection.raster.FaceRaster`), and a point is *directly labelled* by it
when it lies on a face and ``range <= depth * 1.05`` (it wins its pixel or lies within the
5 % depth tolerance of the pixel's point: ``reprojection.depth_tolerance``). Printed: the
share of points directly labelled by at least one viewpoint, with the four horizontal
faces (px py nx ny, the default) and with pz added; and the same for one viewpoint 1.5 m
above the ground at the plot centre (the baseline) and for the five real stations' origins
(for reference: the scanners the cloud came from).

``--fusion N`` then compares fusion rules on N viewpoints with two simulated networks
(there is no trained one in a benchmark): each face pixel's probability is 0.85 where its
nearest point is a stem (``gt_label``), else 0.15, with no noise (a network right on every
pixel: only the geometry errs, mixed pixels and borrowed labels), or plus Gaussian noise of
0.25 in blocks of 8 x 8 pixels (errors that cover a region, as a network's do) and 0.1 per
pixel, drawn anew for each viewpoint, clipped to 0..1; each viewpoint's points are then
labelled by :func:`cubeseg.projection.reproject.reproject_probabilities` (depth mode, 8
neighbours). Printed: the stem IoU and F1 at 0.5 over the merged points of the rule of
:class:`cubeseg.projection.merged.ViewpointSums` (direct views first), of the same with the
5 cm cube mean of :func:`cubeseg.projection.fuse.fuse_probabilities` on top (what
:func:`cubeseg.projection.merged.label_merged` writes), of the plain mean of every
viewpoint's finite value (with and without the cube mean), and of a mean in which a
borrowed value weighs ``BORROWED_WEIGHT`` of a direct one.

Usage::

    .venv/bin/python benchmarks/bench_viewpoints.py --cache /tmp/merged21.npz --fusion 9
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from cubeseg.projection.raster import FaceRaster, project_to_faces
from cubeseg.projection.viewpoints import choose_viewpoints

STATIONS_XY = [(0.0, 0.0), (10.0, 0.0), (0.0, 10.0), (-10.0, 0.0), (0.0, -10.0)]
HORIZONTAL = ("px", "py", "nx", "ny")
WITH_UP = ("px", "py", "nx", "ny", "pz")
TOLERANCE = 0.05


def build_cloud(seed: int, step: float, crop: float) -> dict[str, np.ndarray]:
    """The merged cloud (``xyz``, ``gt``) and the real stations' ``origins``."""
    import laspy

    from cubeseg.synthetic import ScanSettings, write_synthetic_scan

    xyz, gt, origins = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i, xy in enumerate(STATIONS_XY):
            path = Path(tmp) / f"st{i}.laz"
            s = ScanSettings(seed=seed, angular_step_deg=step, frame="plot", station_xy_m=xy)
            summary = write_synthetic_scan(path, s)
            origins.append(summary["scanner_origin_scene"])
            las = laspy.read(str(path))
            xyz.append(np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)]))
            gt.append(np.asarray(las.gt_label, dtype=np.uint8))
            print(f"station {i} at {xy}: {len(las.points)} points", flush=True)
    cloud, truth = np.vstack(xyz), np.concatenate(gt)
    keep = np.hypot(cloud[:, 0], cloud[:, 1]) <= crop
    return {"xyz": cloud[keep], "gt": truth[keep], "origins": np.asarray(origins, np.float64)}


def _view(xyz: np.ndarray, origin: np.ndarray, faces: tuple[str, ...], size: int):
    """One viewpoint's faces, pixels, float32 ranges, (F, S, S) winners and depth."""
    rel = xyz - origin
    rng = np.sqrt(np.einsum("ij,ij->i", rel, rel)).astype(np.float32)
    face, pixel = project_to_faces(rel[:, 0], rel[:, 1], rel[:, 2], rng >= 0.1,
                                   faces=faces, face_size=size)  # fmt: skip
    raster = FaceRaster(len(faces), size)
    raster.add(face, pixel, rng)
    winners, depth, _ = raster.images()
    return face, pixel, rng, winners, depth


def direct(xyz: np.ndarray, origin: np.ndarray, faces: tuple[str, ...], size: int) -> np.ndarray:
    """(N,) bool: the points that ``origin`` labels directly."""
    face, pixel, rng, _, depth = _view(xyz, origin, faces, size)
    on = face >= 0
    out = np.zeros(len(xyz), dtype=bool)
    d = depth.reshape(len(faces), -1)[face[on], pixel[on]].astype(np.float64)
    out[on] = rng[on].astype(np.float64) <= d * (1.0 + TOLERANCE)
    return out


def share(xyz: np.ndarray, origins: np.ndarray, faces: tuple[str, ...], size: int) -> float:
    seen = np.zeros(len(xyz), dtype=bool)
    for o in origins:
        seen |= direct(xyz, o, faces, size)
    return float(seen.mean())


def centre_viewpoint(xyz: np.ndarray, height: float = 1.5) -> np.ndarray:
    """1.5 m above the ground (the 5th percentile of z within 0.5 m) at the plot centre."""
    near = np.hypot(xyz[:, 0], xyz[:, 1]) <= 0.5
    return np.array([[0.0, 0.0, float(np.percentile(xyz[near, 2], 5)) + height]])


def table(cloud: dict[str, np.ndarray], counts: list[int], size: int) -> None:
    xyz = cloud["xyz"]
    print(f"\nmerged cloud: {len(xyz)} points; directly labelled by at least one viewpoint")
    print(f"{'viewpoints':>26} {'px py nx ny':>12} {'+ pz':>8} {'choose s':>9}")
    rows = [("1 at the plot centre", centre_viewpoint(xyz), 0.0)]
    for n in counts:
        t0 = time.perf_counter()
        vps = choose_viewpoints(xyz, n)
        rows.append((f"{n} chosen", vps, time.perf_counter() - t0))
    rows.append(("5 real stations (reference)", cloud["origins"], 0.0))
    for name, vps, seconds in rows:
        four, five = share(xyz, vps, HORIZONTAL, size), share(xyz, vps, WITH_UP, size)
        print(f"{name:>26} {100 * four:11.1f}% {100 * five:7.1f}% {seconds:9.2f}", flush=True)


#: The simulated networks of ``--fusion``: (name, SD of the 8 x 8 block noise, SD per pixel).
NETWORKS = (("right on every pixel", 0.0, 0.0), ("noisy, errors independent per view", 0.25, 0.1))
#: The weight of a borrowed value in the weighted mean printed for comparison.
BORROWED_WEIGHT = 0.25


def _network(
    winner_stem: np.ndarray, empty: np.ndarray, noise: tuple[float, float], rng
) -> np.ndarray:
    """A simulated network's (F, S, S) probabilities (see the module docstring)."""
    f, s, _ = winner_stem.shape
    block = rng.normal(0.0, noise[0], (f, s // 8, s // 8)).repeat(8, axis=1).repeat(8, axis=2)
    prob = np.where(winner_stem, 0.85, 0.15) + block + rng.normal(0.0, noise[1], block.shape)
    prob = np.clip(prob, 0.0, 1.0).astype(np.float32)
    prob[empty] = np.nan
    return prob


def _scores(prob: np.ndarray, gt: np.ndarray) -> str:
    with np.errstate(invalid="ignore"):
        pred = prob >= 0.5
    truth = gt == 1
    tp = np.count_nonzero(pred & truth)
    fp, fn = np.count_nonzero(pred & ~truth), np.count_nonzero(~pred & truth)
    return f"IoU {tp / (tp + fp + fn):.4f}  F1 {2 * tp / (2 * tp + fp + fn):.4f}"


class _Rules:
    """The fusion rules compared, summed one viewpoint at a time."""

    def __init__(self, n: int) -> None:
        from cubeseg.projection.merged import ViewpointSums

        self.sums = ViewpointSums(n)
        self.plain = np.zeros((2, n))  # sum, count
        self.weighted = np.zeros((2, n))

    def add(self, v: int, p, views, n_direct, r) -> None:
        self.sums.add(v, p, views, n_direct, r)
        ok = np.isfinite(p)
        w = np.where(n_direct > 0, 1.0, BORROWED_WEIGHT) * ok
        self.plain += [np.where(ok, p, 0.0), ok]
        self.weighted += [np.where(ok, p, 0.0) * w, w]

    def print(self, xyz: np.ndarray, gt: np.ndarray) -> None:
        from cubeseg.projection.fuse import fuse_probabilities

        with np.errstate(invalid="ignore", divide="ignore"):
            plain = (self.plain[0] / self.plain[1]).astype(np.float32)
            weighted = (self.weighted[0] / self.weighted[1]).astype(np.float32)
        point = self.sums.fused()
        for name, p in [
            ("direct views first (ViewpointSums)", point),
            ("  + 5 cm cube mean (label_merged)", fuse_probabilities(xyz, point, 0.05)),
            ("plain mean of every finite value", plain),
            ("  + 5 cm cube mean", fuse_probabilities(xyz, plain, 0.05)),
            (f"borrowed values weighted {BORROWED_WEIGHT}", weighted),
        ]:
            print(f"  {name:<40} {_scores(p, gt)}")


def fusion(cloud: dict[str, np.ndarray], n: int, size: int) -> None:
    from cubeseg.projection.reproject import reproject_probabilities

    xyz, gt = cloud["xyz"], cloud["gt"]
    rng = np.random.default_rng(5)
    rules = [_Rules(len(xyz)) for _ in NETWORKS]
    for v, origin in enumerate(choose_viewpoints(xyz, n)):
        face, pixel, r, winners, depth = _view(xyz, origin, HORIZONTAL, size)
        stem = np.zeros(depth.shape, dtype=bool)
        stem[winners >= 0] = gt[winners[winners >= 0]] == 1
        on = face >= 0
        n_direct = np.zeros(len(xyz), dtype=np.uint8)
        d = depth.reshape(len(HORIZONTAL), -1)[face[on], pixel[on]].astype(np.float64)
        n_direct[on] = r[on].astype(np.float64) <= d * (1.0 + TOLERANCE)
        for (_, *noise), rule in zip(NETWORKS, rules, strict=True):
            prob = _network(stem, ~np.isfinite(depth), noise, rng)
            p, views = reproject_probabilities(face[None], pixel[None], r, depth[None],
                                               prob[None], xyz=xyz, mode="depth")  # fmt: skip
            rule.add(v, p, views, n_direct, r)
        print(f"  viewpoint {v}: {np.count_nonzero(n_direct)} points direct", flush=True)
    share = 100 * rules[0].sums.directly_labelled.mean()
    for (name, *_), rule in zip(NETWORKS, rules, strict=True):
        print(f"\nfusion of {n} viewpoints ({share:.1f} % direct), network {name}:")
        rule.print(xyz, gt)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=21)
    ap.add_argument("--step", type=float, default=0.2, help="angular step of the stations (deg)")
    ap.add_argument("--crop", type=float, default=20.0, help="radius of the plot kept (m)")
    ap.add_argument("--counts", type=int, nargs="+", default=[1, 5, 9, 13])
    ap.add_argument("--face-size", type=int, default=512)
    ap.add_argument("--fusion", type=int, default=0, help="viewpoints of the fusion test (0: none)")
    ap.add_argument("--cache", type=Path, default=None, help="npz of the merged cloud")
    args = ap.parse_args()
    if args.cache is not None and args.cache.exists():
        cloud = dict(np.load(args.cache))
    else:
        cloud = build_cloud(args.seed, args.step, args.crop)
        if args.cache is not None:
            np.savez(args.cache, **cloud)
    table(cloud, args.counts, args.face_size)
    if args.fusion:
        fusion(cloud, args.fusion, args.face_size)


if __name__ == "__main__":
    main()
