"""Tree inventory of a labelled scan: one row per predicted stem (``docs/inventory.md``).

Each stem instance of the labelled LAZ (``stem_instance`` > 0) gives a row with its
position at breast height (1.3 m above the ground) and at the ground, its diameter at
breast height (DBH) from a robust circle fit to a thin slice of its points, the fit's
quality figures, and why a DBH is missing where none can be trusted.

```python
from cubeseg.inventory.inventory import write_inventory, fit_circle
summary = write_inventory("results/labeled/dataset1/plot1.laz", "results/ground/plot1.parquet",
                          "results/spherical/plot1.parquet", "results/inventory/dataset1/plot1.csv")
```

The fit (:func:`fit_circle`): RANSAC over three-point circles finds the circle most
points lie on (branches, foliage and points of other objects in the slice are outliers),
then a geometric least-squares fit on its inliers, repeated until the inliers settle. A
single station sees at most half of a stem's circumference; such an arc still gives a
DBH when the fit is good (small residual, enough arc, the centre behind the points as
seen from the scanner) and agrees with the fits in slices above and below.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import laspy
import numpy as np
import pandas as pd
from scipy.optimize import least_squares

from cubeseg.errors import ConfigError, FormatError, ScanReadError
from cubeseg.io.files import atomic_output

__all__ = [
    "INVENTORY_COLUMNS",
    "INVENTORY_DEFAULTS",
    "METRICS_COLUMNS",
    "REASONS",
    "CircleFit",
    "CylinderFit",
    "METHODS",
    "arc_coverage_deg",
    "fit_circle",
    "fit_cylinder",
    "measure_stem",
    "read_inventory",
    "scanner_position",
    "surface_centre",
    "VISIBLE_DEG",
    "score_inventory",
    "tree_inventory",
    "write_inventory",
    "write_inventory_metrics",
]

log = logging.getLogger(__name__)

#: The columns of ``results/inventory/{model}/{scan}.csv``, in this order (also the
#: attributes of the GeoPackage layer). Peers that write an inventory (3DFin) use them too.
INVENTORY_COLUMNS: tuple[str, ...] = (
    "tree_id",
    "x",
    "y",
    "z",
    "base_x",
    "base_y",
    "base_z",
    "dbh_m",
    "dbh_method",
    "dbh_reason",
    "fit_residual_m",
    "fit_points",
    "arc_deg",
    "seen_height_m",
    "distance_m",
    "n_stem_points",
    "mean_stem_prob",
)

#: Settings of the DBH measurement (config ``inventory``) and their defaults.
INVENTORY_DEFAULTS: dict[str, Any] = {
    "method": "cylinder",
    "breast_height_m": 1.3,
    "slice_half_width_m": 0.1,
    "max_slice_half_width_m": 0.25,
    "check_heights_m": [1.0, 1.6],
    "cylinder_half_height_m": 0.6,
    "min_points": 15,
    "inlier_threshold_m": 0.015,
    "min_inlier_fraction": 0.5,
    "max_residual_m": 0.01,
    "min_arc_deg": 60.0,
    "max_dbh_se_m": 0.01,
    "dbh_range_m": [0.05, 1.5],
    "max_taper": 0.1,
    "max_slice_difference": 0.1,
    "local_ground": True,
    "ransac_iterations": 300,
}

#: Valid values of ``inventory.method``: a tapered cylinder over the slices, or the
#: breast-height slice's circle alone.
METHODS: tuple[str, ...] = ("cylinder", "circle")

_COS_MAX_TILT = math.cos(math.radians(30.0))
#: Ground points around a stem must spread this far (m, standard deviation) to give a slope;
#: a local ground more than _MAX_GROUND_SHIFT_M from the terrain model is not trusted.
_MIN_GROUND_SPREAD_M = 0.2
_MAX_GROUND_SHIFT_M = 0.5

#: How far around a stem from the direction to the scanner its points can lie (degrees): a
#: station sees less than half of a circle (90 degrees either side, less the tangents'
#: angle), plus 10 degrees for the range noise at the silhouettes.
VISIBLE_DEG = 100.0
_COS_VISIBLE = math.cos(math.radians(VISIBLE_DEG))
_TAN_MAX_TILT = math.tan(math.radians(30.0))

#: Why a row has no DBH (``dbh_reason``; several are joined with ``;``).
REASONS: dict[str, str] = {
    "no_height": "the stem's points have no height above ground (ground.method none?)",
    "too_few_points": "fewer than min_points stem points in the breast-height slice",
    "no_circle": "no circle could be fitted to the slice's points",
    "few_inliers": "less than min_inlier_fraction of the slice's points lie on the circle",
    "high_residual": "the fit's RMS residual exceeds max_residual_m",
    "small_arc": "the inliers cover less than min_arc_deg of the circumference",
    "centre_in_front": "the circle's centre is nearer to the scanner than its points",
    "uncertain": "the diameter's standard error (twice the radius') exceeds max_dbh_se_m",
    "implausible_dbh": "the diameter is outside dbh_range_m",
    "implausible_taper": "the cylinder's radius changes by more than max_taper per metre",
    "inconsistent_slices": "the slices above and below give a different diameter",
}

#: Columns of ``inventory_metrics.csv``.
METRICS_COLUMNS: tuple[str, ...] = (
    "model",
    "scan",
    "trees",
    "matched",
    "with_dbh",
    "dbh_share",
    "dbh_rmse_cm",
    "dbh_bias_cm",
    "dbh_max_error_cm",
    "position_rmse_cm",
    "position_rmse_all_cm",
    "base_rmse_cm",
    "extra",
    "rows",
)

_MIN_RANSAC_POINTS = 3
_RANSAC_SCORE_POINTS = 1500
_LAZ_CHUNK = 2_000_000


# --------------------------------------------------------------------------- circle fit


@dataclass(frozen=True)
class CircleFit:
    """A circle fitted to 2D points.

    Attributes
    ----------
    cx, cy
        Centre (same units as the points).
    r
        Radius.
    residual
        RMS of the inliers' geometric residuals ``|distance to centre - r|``.
    n_inliers
        Points within the inlier threshold of the circle.
    n_points
        Points given to the fit.
    arc_deg
        Angle of the circumference the inliers cover (:func:`arc_coverage_deg`).
    r_se
        Standard error of the radius from the fit's covariance (residual variance times
        the inverse of the normal matrix); large for short arcs and few points.
    inliers
        (N,) bool, the inliers among the given points.
    """

    cx: float
    cy: float
    r: float
    residual: float
    n_inliers: int
    n_points: int
    arc_deg: float
    r_se: float
    inliers: np.ndarray


def arc_coverage_deg(xy: np.ndarray, centre: Sequence[float]) -> float:
    """Angle (degrees) of the circumference around ``centre`` that the points cover.

    The points' directions from the centre are sorted; the covered arc is 360 degrees
    minus the largest gap between neighbouring directions (the wrap-around included).
    One point covers 0 degrees; points all round cover nearly 360.

    Parameters
    ----------
    xy
        (N, 2) points.
    centre
        (cx, cy).

    Examples
    --------
    >>> t = np.radians(np.arange(0, 181, 1.0))
    >>> round(arc_coverage_deg(np.column_stack([np.cos(t), np.sin(t)]), (0, 0)), 6)
    180.0
    """
    xy = np.asarray(xy, dtype=np.float64)
    if len(xy) < 2:
        return 0.0
    ang = np.sort(np.arctan2(xy[:, 1] - centre[1], xy[:, 0] - centre[0]))
    gaps = np.diff(np.concatenate([ang, ang[:1] + 2 * np.pi]))
    return float(np.degrees(2 * np.pi - gaps.max()))


def _circumcircles(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, ...]:
    """Centres and radii of the circles through the triples (a, b, c), each (K, 2)."""
    d = 2.0 * (
        a[:, 0] * (b[:, 1] - c[:, 1])
        + b[:, 0] * (c[:, 1] - a[:, 1])
        + c[:, 0] * (a[:, 1] - b[:, 1])
    )
    a2, b2, c2 = (p[:, 0] ** 2 + p[:, 1] ** 2 for p in (a, b, c))
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = (a2 * (b[:, 1] - c[:, 1]) + b2 * (c[:, 1] - a[:, 1]) + c2 * (a[:, 1] - b[:, 1])) / d
        uy = (a2 * (c[:, 0] - b[:, 0]) + b2 * (a[:, 0] - c[:, 0]) + c2 * (b[:, 0] - a[:, 0])) / d
    r = np.hypot(a[:, 0] - ux, a[:, 1] - uy)
    return ux, uy, r


def _kasa(xy: np.ndarray) -> tuple[float, float, float] | None:
    """Algebraic (Kasa) circle fit: least squares of ``x^2 + y^2 + D x + E y + F = 0``."""
    if len(xy) < 3:
        return None
    a = np.column_stack([xy, np.ones(len(xy))])
    rhs = -(xy[:, 0] ** 2 + xy[:, 1] ** 2)
    sol, *_ = np.linalg.lstsq(a, rhs, rcond=None)
    cx, cy = -sol[0] / 2, -sol[1] / 2
    r2 = cx * cx + cy * cy - sol[2]
    if not np.isfinite(r2) or r2 <= 0:
        return None
    return float(cx), float(cy), float(math.sqrt(r2))


def _geometric(xy: np.ndarray, start: tuple[float, float, float]) -> tuple[float, float, float]:
    """Geometric least-squares circle from ``start`` (Levenberg-Marquardt, numpy only)."""
    if len(xy) < 3:
        return start
    p = np.asarray(start, dtype=np.float64)

    def resid_jac(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dx, dy = xy[:, 0] - p[0], xy[:, 1] - p[1]
        d = np.maximum(np.hypot(dx, dy), 1e-12)
        return d - p[2], np.column_stack([-dx / d, -dy / d, -np.ones(len(xy))])

    res, jac = resid_jac(p)
    cost, lam = float(res @ res), 1e-3
    for _ in range(100):
        hess, grad = jac.T @ jac, jac.T @ res
        try:
            step = np.linalg.solve(hess + lam * np.diag(np.diag(hess)), -grad)
        except np.linalg.LinAlgError:
            break
        trial = p + step
        res_t, jac_t = resid_jac(trial)
        cost_t = float(res_t @ res_t)
        if cost_t <= cost:
            p, res, jac, cost, lam = trial, res_t, jac_t, cost_t, max(lam / 10, 1e-12)
            if np.abs(step).max() <= 1e-10 * (1 + np.abs(p).max()):
                break
        else:
            lam *= 10
            if lam > 1e12:
                break
    return float(p[0]), float(p[1]), abs(float(p[2]))


def _isolated(angles: np.ndarray) -> np.ndarray:
    """Which of these directions (radians) stand apart from the others around the circle.

    A stem's surface is seen as one run of directions; a point whose nearest neighbour in
    direction is more than ``max(5 deg, 4 x the median spacing)`` away is a stray (a leaf, a
    twig that happens to lie on the circle).
    """
    n = len(angles)
    if n < 4:
        return np.zeros(n, dtype=bool)
    order = np.argsort(angles)
    a = angles[order]
    gaps = np.diff(np.concatenate([a, a[:1] + 2 * np.pi]))  # gap after each sorted point
    nearest = np.minimum(gaps, np.roll(gaps, 1))
    limit = max(math.radians(5.0), 4.0 * float(np.median(gaps)))
    out = np.zeros(n, dtype=bool)
    out[order] = nearest > limit
    return out


def _facing(dx: np.ndarray, dy: np.ndarray, view: np.ndarray | None) -> np.ndarray | bool:
    """Whether directions (dx, dy) from a centre lie on the side that ``view`` (the
    direction from the centre to the scanner) can see: within :data:`VISIBLE_DEG`."""
    if view is None:
        return True
    vx, vy = view
    norm = np.maximum(np.hypot(dx, dy), 1e-12) * np.maximum(np.hypot(vx, vy), 1e-12)
    return (dx * vx + dy * vy) / norm > _COS_VISIBLE


def _connected(
    p: np.ndarray, circle: tuple[float, float, float], thr: float, viewpoint: np.ndarray | None
) -> np.ndarray:
    """Points within ``thr`` of the circle on its visible side, without the strays of
    :func:`_isolated`."""
    dx, dy = p[:, 0] - circle[0], p[:, 1] - circle[1]
    view = None if viewpoint is None else viewpoint - np.asarray(circle[:2])
    inl = (np.abs(np.hypot(dx, dy) - circle[2]) < thr) & _facing(dx, dy, view)
    idx = np.flatnonzero(inl)
    inl[idx[_isolated(np.arctan2(dy[idx], dx[idx]))]] = False
    return inl


def fit_circle(
    xy: np.ndarray,
    *,
    inlier_threshold: float = 0.015,
    iterations: int = 300,
    max_radius: float = float("inf"),
    viewpoint: Sequence[float] | None = None,
    seed: int = 0,
) -> CircleFit | None:
    """Fit a circle to 2D points robustly (RANSAC, then geometric least squares).

    Parameters
    ----------
    xy
        (N, 2) points, e.g. a horizontal slice of a stem (metres).
    inlier_threshold
        A point is an inlier when its distance to the circle is below this (about three
        times the range noise; 1.5 cm by default).
    iterations
        RANSAC draws of three points (plus the algebraic fit of all points as one more
        candidate).
    max_radius
        Candidate circles larger than this are ignored.
    viewpoint
        The scanner's (x, y), or None. A single station sees only the side of a stem that
        faces it: with a viewpoint, points more than :data:`VISIBLE_DEG` around the circle
        from the direction to the scanner cannot be the stem's and are never inliers (the
        points of another object behind or beside the stem that happen to lie on the
        circle's far side).
    seed
        Seed of the draws (the result is deterministic for given points and seed).

    Returns
    -------
    CircleFit or None
        None when fewer than 3 points are given or no candidate has 3 inliers.

    Notes
    -----
    Candidates are scored on at most 1,500 of the points (drawn once); the best (most
    inliers) is refined on all points: a geometric fit to its inliers, new inliers, again,
    until the inliers do not change (at most 10 rounds). Inliers that stand apart from the
    others in direction around the centre (nearest neighbour more than 5 degrees and 4
    median spacings away) are strays, not the stem's surface, and are left out. A partial arc (a single station
    sees at most half the circumference) is fine as long as its points span enough of it;
    :func:`arc_coverage_deg` reports how much. Memory: ``iterations x 1,500`` float64
    distances (3.6 MB at the default).

    Examples
    --------
    >>> t = np.radians(np.linspace(-80, 80, 60))
    >>> fit = fit_circle(np.column_stack([2 + 0.2 * np.cos(t), 1 + 0.2 * np.sin(t)]))
    >>> round(fit.r, 4), round(fit.cx, 4), round(fit.cy, 4)
    (0.2, 2.0, 1.0)
    """
    xy = np.asarray(xy, dtype=np.float64)
    n = len(xy)
    if n < _MIN_RANSAC_POINTS:
        return None
    thr = float(inlier_threshold)
    mean = xy.mean(axis=0)
    p = xy - mean  # centred: better conditioned sums
    vp = None if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)[:2] - mean
    rng = np.random.default_rng(seed)
    score_idx = rng.choice(n, size=_RANSAC_SCORE_POINTS, replace=False) if n > 1500 else None
    ps = p if score_idx is None else p[score_idx]
    k = int(iterations)
    tri = rng.integers(0, n, size=(k, 3))
    ux, uy, r = _circumcircles(p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]])
    kasa = _kasa(p)
    if kasa is not None:
        ux, uy, r = np.append(ux, kasa[0]), np.append(uy, kasa[1]), np.append(r, kasa[2])
    ok = np.isfinite(ux) & np.isfinite(uy) & np.isfinite(r) & (r > 0) & (r <= max_radius)
    if not ok.any():
        return None
    ux, uy, r = ux[ok], uy[ok], r[ok]
    dx, dy = ps[None, :, 0] - ux[:, None], ps[None, :, 1] - uy[:, None]
    dist = np.abs(np.hypot(dx, dy) - r[:, None])
    inl = dist < thr
    if vp is not None:
        inl &= _facing(dx, dy, ((vp[0] - ux)[:, None], (vp[1] - uy)[:, None]))
    count = inl.sum(axis=1)
    # most inliers; among equals the smallest summed inlier residual
    cost = np.where(inl, dist, 0.0).sum(axis=1)
    best = int(np.lexsort((cost, -count))[0])
    if count[best] < _MIN_RANSAC_POINTS:
        return None
    circle = (float(ux[best]), float(uy[best]), float(r[best]))
    inliers = _connected(p, circle, thr, vp)
    for _ in range(10):
        if inliers.sum() < _MIN_RANSAC_POINTS:
            break
        circle = _geometric(p[inliers], circle)
        new = _connected(p, circle, thr, vp)
        if np.array_equal(new, inliers):
            break
        inliers = new
    if inliers.sum() < _MIN_RANSAC_POINTS or not (0 < circle[2] <= max_radius):
        return None
    q = p[inliers]
    dx, dy = q[:, 0] - circle[0], q[:, 1] - circle[1]
    dist_c = np.maximum(np.hypot(dx, dy), 1e-12)
    res = dist_c - circle[2]
    jac = np.column_stack([dx / dist_c, dy / dist_c, np.ones(len(q))])
    dof = max(len(q) - 3, 1)
    try:
        cov = np.linalg.inv(jac.T @ jac) * float(np.sum(res * res)) / dof
        r_se = float(math.sqrt(max(cov[2, 2], 0.0)))
    except np.linalg.LinAlgError:
        r_se = float("inf")
    return CircleFit(
        cx=circle[0] + float(mean[0]),
        cy=circle[1] + float(mean[1]),
        r=circle[2],
        residual=float(np.sqrt(np.mean(res * res))),
        n_inliers=int(inliers.sum()),
        n_points=n,
        arc_deg=arc_coverage_deg(q, circle[:2]),
        r_se=r_se,
        inliers=inliers,
    )


# --------------------------------------------------------------------------- cylinder fit


@dataclass(frozen=True)
class CylinderFit:
    """A tapered, leaning cylinder fitted to 3D points around a reference height.

    The axis passes through ``(cx, cy)`` at the reference height and moves by ``lean``
    (x, y) per metre of height; the radius is ``r + taper * (height - reference)``.

    Attributes
    ----------
    cx, cy, r
        Axis position and radius at the reference height.
    taper
        Change of the radius per metre of height (negative: narrowing upwards).
    lean
        (2,) horizontal axis offset per metre of height.
    residual
        RMS of the inliers' radial residuals.
    n_inliers, n_points
        Inliers (within the threshold) and points given.
    arc_deg
        Angle of the circumference the inliers cover around the axis.
    r_se
        Standard error of ``r`` from the fit's covariance.
    inliers
        (N,) bool.
    """

    cx: float
    cy: float
    r: float
    taper: float
    lean: np.ndarray
    residual: float
    n_inliers: int
    n_points: int
    arc_deg: float
    r_se: float
    inliers: np.ndarray


def _cyl_residuals(p: np.ndarray, q: np.ndarray, taper: bool) -> tuple[np.ndarray, ...]:
    """Radial residuals of points q = (x, y, dh) for parameters p, with u, v, d."""
    cx, cy, r = p[0], p[1], p[2]
    t = p[3] if taper else 0.0
    lx, ly = p[-2], p[-1]
    u = q[:, 0] - cx - lx * q[:, 2]
    v = q[:, 1] - cy - ly * q[:, 2]
    d = np.maximum(np.hypot(u, v), 1e-12)
    return d - (r + t * q[:, 2]), u, v, d


def _cyl_jacobian(p: np.ndarray, q: np.ndarray, taper: bool) -> np.ndarray:
    _, u, v, d = _cyl_residuals(p, q, taper)
    cols = [-u / d, -v / d, -np.ones(len(q))]
    if taper:
        cols.append(-q[:, 2])
    cols += [-u * q[:, 2] / d, -v * q[:, 2] / d]
    return np.column_stack(cols)


def fit_cylinder(
    xyh: np.ndarray,
    start: Sequence[float],
    *,
    inlier_threshold: float = 0.015,
    taper: bool = True,
    viewpoint: Sequence[float] | None = None,
) -> CylinderFit | None:
    """Fit a tapered, leaning cylinder to points by geometric least squares on its inliers.

    Parameters
    ----------
    xyh
        (N, 3) points as ``x, y`` and height relative to the reference height (metres).
    start
        ``(cx, cy, r, lean_x, lean_y)`` to start from (e.g. a slice's :func:`fit_circle`).
    inlier_threshold
        Points within this radial distance of the cylinder are inliers.
    taper
        Fit the taper (else a straight cylinder, ``taper = 0``).
    viewpoint
        The scanner's (x, y), or None: as in :func:`fit_circle`, only points on the side of
        the axis that faces it can be inliers.

    Returns
    -------
    CylinderFit or None
        None with fewer than 6 inliers.

    Notes
    -----
    Inliers of the start (within twice the threshold), a Levenberg-Marquardt fit of the
    five or six parameters to them, new inliers, again until they settle (at most 10
    rounds). The slices of one stem are fitted together, so a partial arc gets several
    times the points of one slice and a steadier radius.
    """
    q = np.asarray(xyh, dtype=np.float64)
    if len(q) < 6:
        return None
    mean = q[:, :2].mean(axis=0)
    q = np.column_stack([q[:, :2] - mean, q[:, 2]])
    cx, cy, r, lx, ly = (float(v) for v in start)
    p = np.array([cx - mean[0], cy - mean[1], r] + ([0.0] if taper else []) + [lx, ly])
    thr = float(inlier_threshold)
    vp = None if viewpoint is None else np.asarray(viewpoint, dtype=np.float64)[:2] - mean

    def select(p: np.ndarray, width: float) -> np.ndarray:
        res, u, v, _ = _cyl_residuals(p, q, taper)
        if vp is None:
            return np.abs(res) < width
        # direction from the axis (at each point's height) to the scanner
        view = (vp[0] - p[0] - p[-2] * q[:, 2], vp[1] - p[1] - p[-1] * q[:, 2])
        return (np.abs(res) < width) & _facing(u, v, view)

    inliers = select(p, 2 * thr)
    for _ in range(10):
        if inliers.sum() < 6:
            return None
        sub = q[inliers]
        sol = least_squares(
            lambda x, sub=sub: _cyl_residuals(x, sub, taper)[0],
            p,
            jac=lambda x, sub=sub: _cyl_jacobian(x, sub, taper),
            method="lm",
        )
        p = sol.x
        new = select(p, thr)
        if np.array_equal(new, inliers):
            break
        inliers = new
    if inliers.sum() < 6 or not np.all(np.isfinite(p)) or p[2] <= 0:
        return None
    sub = q[inliers]
    res, u, v, _ = _cyl_residuals(p, sub, taper)
    jac = _cyl_jacobian(p, sub, taper)
    dof = max(len(sub) - len(p), 1)
    try:
        cov = np.linalg.inv(jac.T @ jac) * float(np.sum(res * res)) / dof
        r_se = float(math.sqrt(max(cov[2, 2], 0.0)))
    except np.linalg.LinAlgError:
        r_se = float("inf")
    return CylinderFit(
        cx=float(p[0] + mean[0]),
        cy=float(p[1] + mean[1]),
        r=float(p[2]),
        taper=float(p[3]) if taper else 0.0,
        lean=np.array([p[-2], p[-1]], dtype=np.float64),
        residual=float(np.sqrt(np.mean(res * res))),
        n_inliers=int(inliers.sum()),
        n_points=len(q),
        arc_deg=arc_coverage_deg(np.column_stack([u, v]), (0.0, 0.0)),
        r_se=r_se,
        inliers=inliers,
    )


# --------------------------------------------------------------------------- one stem


def _settings(settings: Mapping[str, Any]) -> dict[str, Any]:
    unknown = sorted(set(settings) - set(INVENTORY_DEFAULTS))
    if unknown:
        raise ConfigError(
            f"unknown inventory setting(s) {', '.join(unknown)}; expected some of "
            f"{', '.join(INVENTORY_DEFAULTS)} (config section inventory, config/README.md)."
        )
    s = {**INVENTORY_DEFAULTS, **settings}
    for key in ("breast_height_m", "slice_half_width_m", "inlier_threshold_m", "max_residual_m",
                "cylinder_half_height_m", "max_dbh_se_m"):  # fmt: skip
        v = s[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not (0 < v < math.inf):
            raise ConfigError(f"inventory.{key} is {v!r}; expected a number > 0 (metres).")
    if float(s["max_slice_half_width_m"]) < float(s["slice_half_width_m"]):
        raise ConfigError(
            f"inventory.max_slice_half_width_m ({s['max_slice_half_width_m']}) is below "
            f"slice_half_width_m ({s['slice_half_width_m']}); set it to at least that."
        )
    lo, hi = (float(v) for v in s["dbh_range_m"])
    if not 0 <= lo < hi:
        raise ConfigError(
            f"inventory.dbh_range_m is {s['dbh_range_m']!r}; expected [min, max] with "
            "0 <= min < max (metres)."
        )
    if int(s["min_points"]) < 6 or int(s["ransac_iterations"]) < 1:
        raise ConfigError(
            "inventory.min_points must be >= 6 and inventory.ransac_iterations >= 1; got "
            f"{s['min_points']!r} and {s['ransac_iterations']!r}."
        )
    if s["method"] not in METHODS:
        raise ConfigError(
            f"inventory.method is {s['method']!r}; expected one of {', '.join(METHODS)}."
        )
    return s


def _lean(xyz: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Horizontal offset of the stem axis per metre of height (2,), from the lower stem's PCA.

    Points up to 4 m above the ground (up to 3 m above the lowest point when the stem is
    seen higher up only); vertical (0, 0) when they span less than 0.5 m or the axis leans
    by more than 30 degrees (not a stem-like direction).
    """
    sel = (h >= 0.2) & (h <= max(4.0, float(h.min()) + 3.0))
    if np.count_nonzero(sel) < 10 or np.ptp(h[sel]) < 0.5:
        return np.zeros(2)
    q = xyz[sel] - xyz[sel].mean(axis=0)
    _, vecs = np.linalg.eigh(q.T @ q)
    axis = vecs[:, -1]
    if abs(axis[2]) < _COS_MAX_TILT:
        return np.zeros(2)
    return axis[:2] / axis[2]


def _slice_fit(
    xyz: np.ndarray,
    h: np.ndarray,
    height: float,
    lean: np.ndarray,
    sxy: np.ndarray,
    s: Mapping[str, Any],
    seed: int,
) -> dict[str, Any]:
    """The RANSAC circle of the slice at ``height`` (points moved along ``lean`` to it)."""
    half = float(s["slice_half_width_m"])
    need = int(s["min_points"])
    while True:
        sel = np.abs(h - height) <= half
        if np.count_nonzero(sel) >= need or half >= float(s["max_slice_half_width_m"]):
            break
        half = min(half * 1.5, float(s["max_slice_half_width_m"]))
    out: dict[str, Any] = {"height": height, "n": int(np.count_nonzero(sel)), "fit": None}
    if out["n"] == 0:
        return out
    xy = xyz[sel, :2] - np.outer(h[sel] - height, lean)
    out["centroid"] = xy.mean(axis=0)
    if out["n"] < need:
        return out
    out["fit"] = fit_circle(
        xy,
        inlier_threshold=float(s["inlier_threshold_m"]),
        iterations=int(s["ransac_iterations"]),
        max_radius=max(4.0 * float(s["dbh_range_m"][1]), 1.0),
        viewpoint=sxy,
        seed=seed,
    )
    if out["fit"] is not None:
        out["xy"] = xy
    return out


def _problems(
    fit: CircleFit | CylinderFit,
    xy_inliers: np.ndarray,
    n_points: int,
    scanner_xy: np.ndarray,
    s: Mapping[str, Any],
) -> list[str]:
    """The quality checks a circle or cylinder fails (:data:`REASONS`)."""
    need = int(s["min_points"])
    out = []
    if fit.n_inliers < need or fit.n_inliers < float(s["min_inlier_fraction"]) * n_points:
        out.append("few_inliers")
    if fit.residual > float(s["max_residual_m"]):
        out.append("high_residual")
    if fit.arc_deg < float(s["min_arc_deg"]):
        out.append("small_arc")
    if 2 * fit.r_se > float(s["max_dbh_se_m"]):
        out.append("uncertain")
    centre_d = math.hypot(fit.cx - scanner_xy[0], fit.cy - scanner_xy[1])
    point_d = float(np.median(np.hypot(*(xy_inliers - scanner_xy).T)))
    if centre_d <= point_d:
        out.append("centre_in_front")
    lo, hi = (float(v) for v in s["dbh_range_m"])
    if not lo <= 2 * fit.r <= hi:
        out.append("implausible_dbh")
    if isinstance(fit, CylinderFit) and abs(fit.taper) > float(s["max_taper"]):
        out.append("implausible_taper")
    return out


def _agree(d1: float, d2: float, tolerance: float) -> bool:
    return abs(d1 - d2) <= tolerance * max(d1, d2)


def _measure(
    xyz: np.ndarray, h: np.ndarray, sxy: np.ndarray, s: Mapping[str, Any], seed: int
) -> dict[str, Any]:
    """DBH, axis and figures of one stem for given heights above ground (one pass)."""
    bh = float(s["breast_height_m"])
    tol = float(s["max_slice_difference"])
    lean = _lean(xyz, h)
    heights = [bh] + [float(v) for v in s["check_heights_m"]]

    fits = []
    for i, hh in enumerate(heights):
        f = _slice_fit(xyz, h, hh, lean, sxy, s, seed + 7919 * i)
        f["problems"] = (
            ["too_few_points" if f["n"] < int(s["min_points"]) else "no_circle"]
            if f["fit"] is None
            else _problems(f["fit"], f["xy"][f["fit"].inliers], f["n"], sxy, s)
        )
        fits.append(f)
    main = fits[0]
    passing = [f for f in fits if not f["problems"]]
    result: dict[str, Any] = {"lean": lean, "fits": fits, "main": main, "dbh": None}
    if s["method"] == "circle":
        fit, problems = main["fit"], list(main["problems"])
        if not problems:
            d = 2 * fit.r
            others = [f for f in passing if f is not main]
            if others and not any(_agree(d, 2 * f["fit"].r, tol) for f in others):
                problems = ["inconsistent_slices"]
        centre = None if fit is None else np.array([fit.cx, fit.cy])
        result.update(fit=fit, problems=problems, centre=centre)
        if not problems:
            result["dbh"] = 2 * fit.r
        return result
    # cylinder over the slices: started from the best slice circle
    with_circle = [f for f in fits if f["fit"] is not None]
    if not with_circle:
        n_core = max((f["n"] for f in fits), default=0)
        reason = (
            "too_few_points"
            if main["n"] < int(s["min_points"]) and n_core < int(s["min_points"])
            else "no_circle"
        )
        result.update(fit=None, problems=[reason], centre=None)
        return result
    start = (
        main
        if main["fit"] is not None and not main["problems"]
        else (passing or [max(with_circle, key=lambda f: f["fit"].n_inliers)])[0]
    )
    c0 = np.array([start["fit"].cx, start["fit"].cy]) + lean * (bh - start["height"])
    half = float(s["cylinder_half_height_m"])
    sel = np.abs(h - bh) <= half
    q = np.column_stack([xyz[sel, :2], h[sel] - bh])
    span_ok = np.ptp(q[:, 2]) >= half if len(q) else False
    fit = fit_cylinder(
        q,
        (c0[0], c0[1], start["fit"].r, lean[0], lean[1]),
        inlier_threshold=float(s["inlier_threshold_m"]),
        taper=bool(span_ok),
        viewpoint=sxy,
    )
    if fit is None:
        result.update(fit=None, problems=["no_circle"], centre=None)
        return result
    qi = q[fit.inliers]
    xy_axis = qi[:, :2] - np.outer(qi[:, 2], fit.lean)
    problems = _problems(fit, xy_axis, len(q), sxy, s)
    third = max(int(s["min_points"]) // 3, 1)
    near = np.count_nonzero(np.abs(qi[:, 2]) <= float(s["max_slice_half_width_m"]))
    below, above = np.count_nonzero(qi[:, 2] < 0), np.count_nonzero(qi[:, 2] > 0)
    if near < int(s["min_points"]) and (below < third or above < third):
        problems.insert(0, "too_few_points")
    if not problems:
        others = passing
        d_at = [2 * (fit.r + fit.taper * (f["height"] - bh)) for f in others]
        if others and not any(
            _agree(d, 2 * f["fit"].r, tol) for d, f in zip(d_at, others, strict=True)
        ):
            problems = ["inconsistent_slices"]
    if np.hypot(*fit.lean) < _TAN_MAX_TILT:
        result["lean"] = fit.lean
    result.update(fit=fit, problems=problems, centre=np.array([fit.cx, fit.cy]))
    if not problems:
        result["dbh"] = 2 * fit.r
    return result


def surface_centre(xy: np.ndarray, scanner_xy: Sequence[float]) -> np.ndarray:
    """The axis of a stem estimated from the points of its visible side alone (no circle).

    A single station sees the near half of a stem; its points, spread evenly across the
    stem's width ``w`` as seen from the scanner, lie on average ``pi / 4 * w / 2`` in front
    of the axis. The estimate is the points' mean moved that far away from the scanner
    (``w`` from the 2nd to the 98th percentile across the line of sight). Only for
    positions of stems without a fitted circle; a partly hidden stem looks narrower, so the
    estimate then lies between the surface and the axis.

    Parameters
    ----------
    xy
        (N, 2) points of one stem's slice.
    scanner_xy
        Scanner position.
    """
    xy = np.asarray(xy, dtype=np.float64)
    c = xy.mean(axis=0)
    u = c - np.asarray(scanner_xy, dtype=np.float64)[:2]
    norm = math.hypot(*u)
    if len(xy) < 2 or norm == 0:
        return c
    return c + u / norm * (math.pi / 4) * _half_width(xy, scanner_xy)


def _half_width(xy: np.ndarray, scanner_xy: Sequence[float]) -> float:
    """Half the width of the points across the line of sight (2nd to 98th percentile)."""
    c = xy.mean(axis=0)
    u = c - np.asarray(scanner_xy, dtype=np.float64)[:2]
    norm = math.hypot(*u)
    if len(xy) < 2 or norm == 0:
        return 0.0
    across = (xy - c) @ (np.array([-u[1], u[0]]) / norm)
    return float(np.percentile(across, 98) - np.percentile(across, 2)) / 2


def _local_ground(
    ground_xyz: np.ndarray, ground_tree: Any, base_xy: np.ndarray, inner_m: float
) -> float | None:
    """Ground elevation under a stem: a robust plane through the ground points around it.

    The ground points between ``inner_m`` and ``inner_m + 1`` m (``+ 2`` m when fewer than
    15) horizontally from ``base_xy``; a least-squares plane, points more than
    ``max(3 MAD, 3 cm)`` off it dropped, fitted again; its height at ``base_xy``. Points
    that do not spread over at least 0.2 m (standard deviation) in every horizontal
    direction cannot hold a slope: then a level plane (their median). None with fewer
    than 15 points.
    """
    for width in (1.0, 2.0):
        idx = ground_tree.query_ball_point(base_xy, inner_m + width)
        if len(idx) == 0:
            continue
        g = ground_xyz[np.asarray(idx)]
        d = np.hypot(g[:, 0] - base_xy[0], g[:, 1] - base_xy[1])
        g = g[d >= inner_m]
        if len(g) >= 15:
            break
    else:
        return None
    if len(g) < 15:
        return None
    a = np.column_stack([np.ones(len(g)), g[:, 0] - base_xy[0], g[:, 1] - base_xy[1]])
    if np.linalg.eigvalsh(np.cov(a[:, 1:].T))[0] < _MIN_GROUND_SPREAD_M**2:
        a = a[:, :1]  # a patch, not a ring: no slope to be had from it
    keep = np.ones(len(g), dtype=bool)
    for _ in range(3):
        coef, *_ = np.linalg.lstsq(a[keep], g[keep, 2], rcond=None)
        res = g[:, 2] - a @ coef
        mad = float(np.median(np.abs(res[keep] - np.median(res[keep]))))
        new = np.abs(res) <= max(3 * 1.4826 * mad, 0.03)
        if new.sum() < 15 or np.array_equal(new, keep):
            break
        keep = new
    return float(coef[0])


def measure_stem(
    xyz: np.ndarray,
    height_m: np.ndarray,
    *,
    scanner_xy: Sequence[float] = (0.0, 0.0),
    ground_xyz: np.ndarray | None = None,
    ground_tree: Any = None,
    seed: int = 0,
    **settings: Any,
) -> dict[str, Any]:
    """Position, DBH and quality figures of one stem from its points.

    Parameters
    ----------
    xyz
        (N, 3) float64 points of one stem instance (the scan's coordinates, metres).
    height_m
        (N,) height above ground of each point (NaN where unknown), from the ground rule.
    scanner_xy
        Horizontal scanner position in the same coordinates (for ``distance_m`` and the
        check that the fitted centre lies behind the visible surface).
    ground_xyz, ground_tree
        The scan's ground points (G, 3) and a ``scipy.spatial.cKDTree`` of their ``x, y``:
        with ``local_ground`` the stem's base elevation comes from the ground around it
        (:func:`_local_ground`) instead of the ground rule's terrain model. None: the
        terrain model.
    seed
        Seed of the RANSAC draws (the workflow passes the instance id).
    **settings
        See :data:`INVENTORY_DEFAULTS` (config ``inventory``).

    Returns
    -------
    dict
        The :data:`INVENTORY_COLUMNS` except ``tree_id``, ``n_stem_points`` and
        ``mean_stem_prob``.

    Notes
    -----
    See ``docs/inventory.md``. Heights: first the ground rule's; then, with a local ground
    elevation ``base_z``, ``z - base_z`` (height above the stem's base point) and the fits
    again. Slices (``slice_half_width_m`` around ``breast_height_m`` and each of
    ``check_heights_m``, widened up to ``max_slice_half_width_m`` while they hold fewer than
    ``min_points``) are cut along the stem's lean and fitted by :func:`fit_circle`. With
    ``method: cylinder`` the points within ``cylinder_half_height_m`` of breast height are
    fitted together by :func:`fit_cylinder`, started from the breast-height circle (or the
    best slice). The DBH is the diameter at breast height when the fit passes every check
    (:data:`REASONS`) and a passing slice agrees with it; else empty, with the reasons.
    ``x, y`` are the fitted axis at breast height, or without a fit the mean of the slice's
    points (the visible surface: nearer to the scanner than the axis by up to a radius);
    ``base_x, base_y`` the axis followed down along the lean to the ground; ``z`` is
    ``base_z + breast_height_m``.
    """
    s = _settings(settings)
    xyz = np.asarray(xyz, dtype=np.float64)
    h = np.asarray(height_m, dtype=np.float64)
    sxy = np.asarray(scanner_xy, dtype=np.float64)[:2]
    bh = float(s["breast_height_m"])
    row: dict[str, Any] = {
        "dbh_m": np.nan,
        "dbh_method": "",
        "dbh_reason": "",
        "fit_residual_m": np.nan,
        "fit_points": 0,
        "arc_deg": np.nan,
    }
    finite = np.isfinite(h)
    if not finite.any():
        # no ground heights: position from the points, ground at the lowest point
        zmin = float(xyz[:, 2].min())
        c = xyz[:, :2].mean(axis=0)
        row.update(x=c[0], y=c[1], z=zmin + bh, base_x=c[0], base_y=c[1], base_z=zmin)
        row.update(dbh_reason="no_height", seen_height_m=float(np.ptp(xyz[:, 2])))
        row["distance_m"] = float(math.hypot(c[0] - sxy[0], c[1] - sxy[1]))
        return row
    xyz, h = xyz[finite], h[finite]
    terrain = xyz[:, 2] - h  # the ground rule's terrain model under each point
    base_z = float(np.median(terrain[h <= max(float(h.min()), bh) + 0.5]))
    if s["local_ground"] and ground_tree is not None and ground_xyz is not None:
        # the ground around the stem's foot, found from its visible side at breast height
        lean0 = _lean(xyz, h)
        sel = np.abs(h - bh) <= float(s["max_slice_half_width_m"])
        if not sel.any():
            sel = h <= float(h.min()) + 1.0
        pts = xyz[sel, :2] - np.outer(h[sel] - bh, lean0)
        base_xy = surface_centre(pts, sxy) - lean0 * bh
        inner = min(_half_width(pts, sxy), 1.0) + 0.15
        local = _local_ground(ground_xyz, ground_tree, base_xy, inner)
        if local is not None and abs(local - base_z) <= _MAX_GROUND_SHIFT_M:
            base_z = local
            h = xyz[:, 2] - base_z
    result = _measure(xyz, h, sxy, s, seed)
    fit = result["fit"]
    if fit is not None:
        row.update(fit_residual_m=fit.residual, fit_points=fit.n_inliers, arc_deg=fit.arc_deg)
    else:
        row["fit_points"] = int(result["main"]["n"])
    if result["dbh"] is not None:
        row.update(dbh_m=result["dbh"], dbh_method=s["method"])
    else:
        row["dbh_reason"] = ";".join(result["problems"])
    lean = result["lean"]
    fit_ok = fit is not None and not {"implausible_dbh", "centre_in_front"} & set(
        result["problems"]
    )
    if result["centre"] is not None and fit_ok:
        c_bh = np.asarray(result["centre"])
    elif "centroid" in result["main"]:
        sel = np.abs(h - bh) <= float(s["max_slice_half_width_m"])
        pts = xyz[sel, :2] - np.outer(h[sel] - bh, lean)
        c_bh = surface_centre(pts, sxy)
    else:  # nothing at breast height: the lower stem's points, along the lean
        sel = h <= max(float(h.min()) + 1.0, bh)
        c_low = surface_centre(xyz[sel, :2] - np.outer(h[sel] - h[sel].mean(), lean), sxy)
        c_bh = c_low + lean * (bh - h[sel].mean())
    base = c_bh - lean * bh
    row.update(
        x=float(c_bh[0]),
        y=float(c_bh[1]),
        z=base_z + bh,
        base_x=float(base[0]),
        base_y=float(base[1]),
        base_z=base_z,
        seen_height_m=float(h.max()),
        distance_m=float(math.hypot(c_bh[0] - sxy[0], c_bh[1] - sxy[1])),
    )
    return row


# --------------------------------------------------------------------------- one scan


def tree_inventory(
    xyz: np.ndarray,
    height_m: np.ndarray,
    instance: np.ndarray,
    stem_prob: np.ndarray | None = None,
    *,
    scanner_xy: Sequence[float] = (0.0, 0.0),
    ground_xyz: np.ndarray | None = None,
    **settings: Any,
) -> pd.DataFrame:
    """The inventory table of one scan's stem points (one row per instance).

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
        Horizontal scanner position in the points' coordinates.
    ground_xyz
        (G, 3) the scan's ground points, for the stems' local ground elevation
        (``local_ground``); None: the heights' terrain model.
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
    s = _settings(settings)
    xyz = np.asarray(xyz, dtype=np.float64)
    inst = np.asarray(instance).astype(np.int64)
    h = np.asarray(height_m, dtype=np.float64)
    if xyz.shape != (len(inst), 3) or h.shape != inst.shape:
        raise ValueError(
            f"xyz {xyz.shape}, height_m {h.shape} and instance {inst.shape} must be (M, 3), "
            "(M,) and (M,) for the same M points"
        )
    prob = None if stem_prob is None else np.asarray(stem_prob, dtype=np.float64)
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
    for tid, a, b in zip(ids, starts, ends, strict=True):
        pts = idx[a:b]
        row = measure_stem(
            xyz[pts],
            h[pts],
            scanner_xy=scanner_xy,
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
    return _frame(rows)


def _frame(rows: list[dict[str, Any]]) -> pd.DataFrame:
    df = pd.DataFrame(rows, columns=list(INVENTORY_COLUMNS))
    for c in ("tree_id", "fit_points", "n_stem_points"):
        df[c] = df[c].astype(np.int64)
    for c in ("dbh_method", "dbh_reason"):
        df[c] = df[c].fillna("").astype(str)
    for c in INVENTORY_COLUMNS:
        if c not in ("tree_id", "fit_points", "n_stem_points", "dbh_method", "dbh_reason"):
            df[c] = df[c].astype(np.float64)
    return df


def scanner_position(spherical_parquet: str | os.PathLike[str]) -> np.ndarray:
    """The scanner's position (3,) in the scan file's coordinates, from the spherical Parquet.

    The spherical stage stores the configured ``origin`` and ``yaw_deg`` and the file's own
    pose (E57 pose, PTX transform) in its metadata: the scanner sits at the configured
    origin of the pose-undone frame, ``R(q) origin + t`` in the file's coordinates.
    """
    import json

    import pyarrow.parquet as pq

    from cubeseg.io.readers import quaternion_to_matrix

    try:
        raw = pq.read_schema(str(spherical_parquet)).metadata or {}
    except Exception as exc:
        raise FormatError(
            f"{spherical_parquet}: cannot read the spherical Parquet ({exc}); re-run the "
            "spherical rule."
        ) from exc
    meta = {k.decode(): v.decode() for k, v in raw.items()}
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


def _read_stem_points(
    path: str | os.PathLike[str], ground: np.ndarray | None = None
) -> _StemPoints:
    """The stem points (``stem_instance > 0``) of a labelled LAZ, and its ground points.

    ``ground`` is the (N,) ground flag of every point in the LAZ's order (the ground file);
    the points it flags are returned as ``ground_xyz``.
    """
    try:
        reader = laspy.open(str(path))
    except Exception as exc:
        raise ScanReadError(
            f"{path}: cannot open the labelled scan ({exc}); re-run the reproject rule."
        ) from exc
    with reader:
        names = set(reader.header.point_format.dimension_names)
        if "stem_instance" not in names:
            raise FormatError(
                f"{path}: the labelled scan has no stem_instance dimension (found "
                f"{', '.join(sorted(names))}); expected a file written by the reproject rule. "
                "Re-run it."
            )
        header = reader.header
    has_prob = "stem_prob" in names
    sel = (
        laspy.DecompressionSelection.XY_RETURNS_CHANNEL
        | laspy.DecompressionSelection.Z
        | laspy.DecompressionSelection.ALL_EXTRA_BYTES
    )
    parts: dict[str, list[np.ndarray]] = {"xyz": [], "i": [], "p": [], "idx": [], "g": []}
    n = 0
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
    except (laspy.errors.LaspyException, ValueError, OSError) as exc:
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
    )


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
    import pyarrow.parquet as pq

    from cubeseg.inventory.gpkg import crs_from_las_header, write_points_gpkg
    from cubeseg.pointcloud.ground import read_ground

    t0 = time.perf_counter()
    s = _settings(settings)
    n = _point_count(labeled_laz)
    try:
        n_sph = pq.read_metadata(str(spherical_parquet)).num_rows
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
    header = pts.header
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


def read_inventory(path: str | os.PathLike[str]) -> pd.DataFrame:
    """Read an inventory CSV (ours or a peer's), checking its columns."""
    try:
        df = pd.read_csv(path, keep_default_na=False, na_values=[""])
    except Exception as exc:
        raise FormatError(f"{path}: cannot read the inventory CSV ({exc}).") from exc
    missing = [c for c in INVENTORY_COLUMNS if c not in df.columns]
    if missing:
        raise FormatError(
            f"{path}: the inventory lacks column(s) {', '.join(missing)} (found "
            f"{', '.join(df.columns)}); expected {', '.join(INVENTORY_COLUMNS)} "
            "(cubeseg.inventory.inventory.INVENTORY_COLUMNS). Re-run the rule that wrote it."
        )
    for c in ("dbh_method", "dbh_reason"):
        df[c] = df[c].astype(object).where(df[c].notna(), "").astype(str)
    return df


# --------------------------------------------------------------------------- scoring


def score_inventory(
    inventory: pd.DataFrame,
    truth: pd.DataFrame,
    *,
    scanner_xy: Sequence[float] = (0.0, 0.0),
    detection_range_m: float = 15.0,
    match_distance_m: float = 0.5,
) -> tuple[dict[str, Any], pd.DataFrame]:
    """Score an inventory against a scan's truth table (``{scan}.trees.csv``).

    Parameters
    ----------
    inventory
        The inventory (:data:`INVENTORY_COLUMNS`).
    truth
        The tree table: ``tree_id``, ``base_x, base_y``, ``x, y`` (at 1.3 m), ``dbh_m`` and,
        when present, ``n_stem_points`` (trees without stem points in the scan are not
        counted).
    scanner_xy
        Horizontal scanner position.
    detection_range_m
        Trees whose base lies within this horizontal distance of the scanner are scored.
    match_distance_m
        A row and a tree match when their bases are at most this far apart horizontally
        (one to one, the smallest summed distance: Hungarian algorithm).

    Returns
    -------
    (dict, DataFrame)
        The figures (:data:`METRICS_COLUMNS` without ``model`` and ``scan``, plus the sums
        ``dbh_sq_err``, ``dbh_err``, ``pos_sq_err``, ``base_sq_err``) and the matched pairs
        (``tree_id`` of the truth, ``row_id``, ``true_dbh_m``, ``dbh_m``, position errors).
    """
    from scipy.optimize import linear_sum_assignment

    sx, sy = (float(v) for v in scanner_xy[:2])
    t = truth
    if "n_stem_points" in t.columns:
        t = t[t["n_stem_points"] > 0]
    t = t[np.hypot(t["base_x"] - sx, t["base_y"] - sy) <= detection_range_m].reset_index(drop=True)
    inv = inventory.reset_index(drop=True)
    tb = t[["base_x", "base_y"]].to_numpy(np.float64)
    pb = inv[["base_x", "base_y"]].to_numpy(np.float64)
    pairs = pd.DataFrame(
        columns=["tree_id", "row_id", "true_dbh_m", "dbh_m", "position_err_m", "base_err_m"]
    )
    matched_rows: set[int] = set()
    if len(tb) and len(pb):
        d = np.hypot(tb[:, None, 0] - pb[None, :, 0], tb[:, None, 1] - pb[None, :, 1])
        d = np.where(np.isfinite(d), d, np.inf)
        big = 1e6
        cost = np.where(d <= match_distance_m, d, big)
        ti, pi = linear_sum_assignment(cost)
        ok = cost[ti, pi] < big
        ti, pi = ti[ok], pi[ok]
        matched_rows = set(pi.tolist())
        pos = np.hypot(
            t["x"].to_numpy()[ti] - inv["x"].to_numpy()[pi],
            t["y"].to_numpy()[ti] - inv["y"].to_numpy()[pi],
        )
        pairs = pd.DataFrame(
            {
                "tree_id": t["tree_id"].to_numpy()[ti],
                "row_id": inv["tree_id"].to_numpy()[pi],
                "true_dbh_m": t["dbh_m"].to_numpy(np.float64)[ti],
                "dbh_m": inv["dbh_m"].to_numpy(np.float64)[pi],
                "position_err_m": pos,
                "base_err_m": d[ti, pi],
            }
        )
    in_range = np.hypot(pb[:, 0] - sx, pb[:, 1] - sy) <= detection_range_m
    extra = int(sum(1 for i in np.flatnonzero(in_range) if i not in matched_rows))
    has = np.isfinite(pairs["dbh_m"].to_numpy(np.float64)) if len(pairs) else np.zeros(0, bool)
    err = (pairs["dbh_m"].to_numpy(np.float64) - pairs["true_dbh_m"].to_numpy(np.float64))[has]
    pos_err = pairs["position_err_m"].to_numpy(np.float64)
    base_err = pairs["base_err_m"].to_numpy(np.float64)
    figures = {
        "trees": int(len(t)),
        "matched": int(len(pairs)),
        "with_dbh": int(has.sum()),
        "extra": extra,
        "rows": int(len(inv)),
        "dbh_sq_err": float(np.sum(err**2)),
        "dbh_err": float(np.sum(err)),
        "dbh_max_err": float(np.max(np.abs(err))) if err.size else np.nan,
        "pos_sq_err": float(np.sum(pos_err[has] ** 2)),
        "pos_all_sq_err": float(np.sum(pos_err**2)),
        "base_sq_err": float(np.sum(base_err**2)),
    }
    figures.update(_ratios(figures))
    return figures, pairs


def _ratios(f: Mapping[str, Any]) -> dict[str, float]:
    """The shares and RMS figures of summed counts (cm)."""
    w, m = f["with_dbh"], f["matched"]
    return {
        "dbh_share": f["with_dbh"] / f["trees"] if f["trees"] else 0.0,
        "dbh_rmse_cm": 100 * math.sqrt(f["dbh_sq_err"] / w) if w else np.nan,
        "dbh_bias_cm": 100 * f["dbh_err"] / w if w else np.nan,
        "dbh_max_error_cm": 100 * f["dbh_max_err"] if w else np.nan,
        "position_rmse_cm": 100 * math.sqrt(f["pos_sq_err"] / w) if w else np.nan,
        "position_rmse_all_cm": 100 * math.sqrt(f["pos_all_sq_err"] / m) if m else np.nan,
        "base_rmse_cm": 100 * math.sqrt(f["base_sq_err"] / m) if m else np.nan,
    }


def write_inventory_metrics(
    entries: Sequence[Mapping[str, Any]],
    out_csv: str | os.PathLike[str],
    *,
    detection_range_m: float = 15.0,
    match_distance_m: float = 0.5,
) -> pd.DataFrame:
    """Score every (model, scan) inventory that has a truth table; write ``inventory_metrics.csv``.

    Parameters
    ----------
    entries
        One mapping per (model, scan): ``model``, ``scan``, ``inventory`` (CSV path),
        ``truth`` (``{scan}.trees.csv`` path, or None for a scan without truth: skipped)
        and ``scanner`` (its scanner position, [x, y] or [x, y, z]).
    out_csv
        Output CSV, written atomically: one row per scored (model, scan), then one row
        per model with scan ``all`` (counts summed, figures recomputed from the sums).
    detection_range_m, match_distance_m
        See :func:`score_inventory`.

    Returns
    -------
    pandas.DataFrame
        The table written (:data:`METRICS_COLUMNS`).
    """
    rows: list[dict[str, Any]] = []
    sums: dict[str, dict[str, Any]] = {}
    for e in entries:
        if not e.get("truth"):
            log.info("%s/%s: no truth table, not scored", e["model"], e["scan"])
            continue
        truth = pd.read_csv(e["truth"])
        inv = read_inventory(e["inventory"])
        fig, _ = score_inventory(
            inv,
            truth,
            scanner_xy=e.get("scanner", (0.0, 0.0)),
            detection_range_m=detection_range_m,
            match_distance_m=match_distance_m,
        )
        rows.append({"model": e["model"], "scan": e["scan"], **fig})
        acc = sums.setdefault(e["model"], {})
        for k in ("trees", "matched", "with_dbh", "extra", "rows", "dbh_sq_err", "dbh_err",
                  "pos_sq_err", "pos_all_sq_err", "base_sq_err"):  # fmt: skip
            acc[k] = acc.get(k, 0) + fig[k]
        acc["dbh_max_err"] = np.nanmax([acc.get("dbh_max_err", np.nan), fig["dbh_max_err"]])
    for model, acc in sums.items():
        rows.append({"model": model, "scan": "all", **acc, **_ratios(acc)})
    df = pd.DataFrame(rows, columns=list(METRICS_COLUMNS))
    with atomic_output(out_csv) as tmp:
        df.to_csv(tmp, index=False, float_format="%.4f")
    return df
