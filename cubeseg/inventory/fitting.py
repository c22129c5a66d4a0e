"""Robust circle and cylinder fits to the points of a stem (``docs/inventory.md``).

:func:`fit_circle`: RANSAC over three-point circles finds the circle most points lie on
(branches, foliage and points of other objects in the slice are outliers), then a geometric
least-squares fit on its inliers, repeated until the inliers settle. :func:`fit_cylinder`
fits a tapered, leaning cylinder to the points of several slices at once, started from a
slice's circle. A single station sees at most half of a stem's circumference: both fits
take the scanner's position, so that points on the far side are never inliers. A plot of
several registered stations gives each point its own station's position (an (N, 2)
``viewpoint``): a point can then be an inlier on the side of the stem that faces the station
that saw it, and the stations together can cover the whole circle.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

__all__ = [
    "VISIBLE_DEG",
    "StemFit",
    "CircleFit",
    "CylinderFit",
    "arc_coverage_deg",
    "fit_circle",
    "fit_cylinder",
]

#: How far around a stem from the direction to the scanner its points can lie (degrees): a
#: station sees less than half of a circle (90 degrees either side, less the tangents'
#: angle), plus 10 degrees for the range noise at the silhouettes.
VISIBLE_DEG = 100.0
_COS_VISIBLE = math.cos(math.radians(VISIBLE_DEG))

_MIN_RANSAC_POINTS = 3
_RANSAC_SCORE_POINTS = 1500


@dataclass(frozen=True)
class StemFit:
    """What a circle and a cylinder fit have in common: the axis, the radius and the figures.

    Attributes
    ----------
    cx, cy
        Centre (same units as the points); of a cylinder, the axis at the reference height.
    r
        Radius (of a cylinder, at the reference height).
    residual
        RMS of the inliers' geometric residuals ``|distance to the axis - r|``.
    n_inliers
        Points within the inlier threshold of the circle or cylinder.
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


@dataclass(frozen=True)
class CircleFit(StemFit):
    """A circle fitted to 2D points (:func:`fit_circle`); the attributes of :class:`StemFit`."""


@dataclass(frozen=True)
class CylinderFit(StemFit):
    """A tapered, leaning cylinder fitted to 3D points around a reference height.

    The axis passes through ``(cx, cy)`` at the reference height and moves by ``lean``
    (x, y) per metre of height; the radius is ``r + taper * (height - reference)``. The
    attributes of :class:`StemFit`, and:

    Attributes
    ----------
    taper
        Change of the radius per metre of height (negative: narrowing upwards).
    lean
        (2,) horizontal axis offset per metre of height.
    """

    taper: float
    lean: np.ndarray


def _radius_se(jac: np.ndarray, res: np.ndarray, radius_column: int = 2) -> float:
    """Standard error of the radius: residual variance times the inverse normal matrix."""
    dof = max(len(res) - jac.shape[1], 1)
    try:
        cov = np.linalg.inv(jac.T @ jac) * float(np.sum(res * res)) / dof
        return float(math.sqrt(max(cov[radius_column, radius_column], 0.0)))
    except np.linalg.LinAlgError:
        return float("inf")


def arc_coverage_deg(
    xy: np.ndarray, centre: Sequence[float], groups: np.ndarray | None = None
) -> float:
    """Angle (degrees) of the circumference around ``centre`` that the points cover.

    The points' directions from the centre are sorted; the covered arc is 360 degrees
    minus the largest gap between neighbouring directions (the wrap-around included).
    One point covers 0 degrees; points all round cover nearly 360.

    With ``groups`` (the station of each point, a plot of several stations) each
    station's points cover their own arc so, and the coverage is the angle of the union of
    those arcs: two stations' slivers on either side of a stem cover the slivers, not the
    circumference between them. One group gives the same angle as none.

    Parameters
    ----------
    xy
        (N, 2) points.
    centre
        (cx, cy).
    groups
        (N,) integer label of each point's station, or None.

    Examples
    --------
    >>> t = np.radians(np.arange(0, 181, 1.0))
    >>> round(arc_coverage_deg(np.column_stack([np.cos(t), np.sin(t)]), (0, 0)), 6)
    180.0
    """
    xy = np.asarray(xy, dtype=np.float64)
    if groups is not None and len(np.unique(groups)) > 1:
        return _union_arc_deg(xy, centre, np.asarray(groups))
    if len(xy) < 2:
        return 0.0
    ang = np.sort(np.arctan2(xy[:, 1] - centre[1], xy[:, 0] - centre[0]))
    gaps = np.diff(np.concatenate([ang, ang[:1] + 2 * np.pi]))
    return float(np.degrees(2 * np.pi - gaps.max()))


def _union_arc_deg(xy: np.ndarray, centre: Sequence[float], groups: np.ndarray) -> float:
    """The angle of the union of each group's arc (:func:`arc_coverage_deg` of one group:
    its directions from the end of its largest gap round to the start of it)."""
    spans = []  # (start, end) in radians, start in [0, 2 pi), end > start
    for g in np.unique(groups):
        q = xy[groups == g]
        if len(q) < 2:
            continue
        ang = np.sort(np.mod(np.arctan2(q[:, 1] - centre[1], q[:, 0] - centre[0]), 2 * np.pi))
        gaps = np.diff(np.concatenate([ang, ang[:1] + 2 * np.pi]))
        k = int(np.argmax(gaps))
        start = ang[(k + 1) % len(ang)]
        end = start + 2 * np.pi - gaps[k]
        spans += [(start, min(end, 2 * np.pi))] + (
            [(0.0, end - 2 * np.pi)] if end > 2 * np.pi else []
        )
    total, reach = 0.0, 0.0
    for a, b in sorted(spans):
        if b > reach:
            total += b - max(a, reach)
            reach = b
    return float(np.degrees(total))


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


def _towards(
    viewpoint: np.ndarray, cx: float | np.ndarray, cy: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray] | np.ndarray:
    """The direction from a centre to the scanner: of a (2,) viewpoint, or per point of an
    (N, 2) one (each point's own station)."""
    if viewpoint.ndim == 1:
        return viewpoint - np.asarray((cx, cy))
    return viewpoint[:, 0] - cx, viewpoint[:, 1] - cy


def _viewpoints(
    viewpoint: Sequence[float] | np.ndarray | None, n: int, mean: np.ndarray
) -> np.ndarray | None:
    """The viewpoint, (2,) or (N, 2) per point, checked and moved by the points' ``mean``."""
    if viewpoint is None:
        return None
    vp = np.asarray(viewpoint, dtype=np.float64)
    if vp.ndim == 2 and (vp.shape[0] != n or vp.shape[1] < 2):
        raise ValueError(
            f"viewpoint has shape {vp.shape}; expected (2,), one scanner, or ({n}, 2), the "
            "station of each of the points"
        )
    return vp[..., :2] - mean


def _station_groups(vp: np.ndarray | None, inliers: np.ndarray) -> np.ndarray | None:
    """The station of each inlier (a label per distinct per-point viewpoint), or None for
    one scanner."""
    if vp is None or vp.ndim == 1:
        return None
    return np.unique(vp[inliers], axis=0, return_inverse=True)[1].ravel()


def _connected(
    p: np.ndarray, circle: tuple[float, float, float], thr: float, viewpoint: np.ndarray | None
) -> np.ndarray:
    """Points within ``thr`` of the circle on its visible side, without the strays of
    :func:`_isolated`."""
    dx, dy = p[:, 0] - circle[0], p[:, 1] - circle[1]
    view = None if viewpoint is None else _towards(viewpoint, circle[0], circle[1])
    inl = (np.abs(np.hypot(dx, dy) - circle[2]) < thr) & _facing(dx, dy, view)
    idx = np.flatnonzero(inl)
    inl[idx[_isolated(np.arctan2(dy[idx], dx[idx]))]] = False
    return inl


def _ransac_circle(
    p: np.ndarray,
    thr: float,
    iterations: int,
    max_radius: float,
    vp: np.ndarray | None,
    seed: int,
) -> tuple[float, float, float] | None:
    """The candidate circle (cx, cy, r) with most inliers among the three-point circles of
    ``iterations`` seeded draws and the algebraic fit, scored on at most 1,500 points."""
    n = len(p)
    rng = np.random.default_rng(seed)
    score_idx = rng.choice(n, size=_RANSAC_SCORE_POINTS, replace=False) if n > 1500 else None
    ps = p if score_idx is None else p[score_idx]
    tri = rng.integers(0, n, size=(iterations, 3))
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
    if vp is not None and vp.ndim == 1:
        inl &= _facing(dx, dy, ((vp[0] - ux)[:, None], (vp[1] - uy)[:, None]))
    elif vp is not None:  # each point's own station
        vs = vp if score_idx is None else vp[score_idx]
        inl &= _facing(dx, dy, (vs[None, :, 0] - ux[:, None], vs[None, :, 1] - uy[:, None]))
    count = inl.sum(axis=1)
    # most inliers; among equals the smallest summed inlier residual
    cost = np.where(inl, dist, 0.0).sum(axis=1)
    best = int(np.lexsort((cost, -count))[0])
    if count[best] < _MIN_RANSAC_POINTS:
        return None
    return float(ux[best]), float(uy[best]), float(r[best])


def _refine_circle(
    p: np.ndarray, circle: tuple[float, float, float], thr: float, vp: np.ndarray | None
) -> tuple[tuple[float, float, float], np.ndarray]:
    """Geometric fits to the inliers, new inliers, again until they settle (10 rounds)."""
    inliers = _connected(p, circle, thr, vp)
    for _ in range(10):
        if inliers.sum() < _MIN_RANSAC_POINTS:
            break
        circle = _geometric(p[inliers], circle)
        new = _connected(p, circle, thr, vp)
        if np.array_equal(new, inliers):
            break
        inliers = new
    return circle, inliers


def fit_circle(
    xy: np.ndarray,
    *,
    inlier_threshold: float = 0.015,
    iterations: int = 300,
    max_radius: float = float("inf"),
    viewpoint: Sequence[float] | np.ndarray | None = None,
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
        circle's far side). An (N, 2) array gives each point its own scanner (a plot of
        several registered stations): a point can be an inlier only on the side of the
        circle that faces the station that saw it, so that stations on several sides
        together give the whole circle.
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
    vp = _viewpoints(viewpoint, n, mean)
    circle = _ransac_circle(p, thr, int(iterations), max_radius, vp, seed)
    if circle is None:
        return None
    circle, inliers = _refine_circle(p, circle, thr, vp)
    if inliers.sum() < _MIN_RANSAC_POINTS or not (0 < circle[2] <= max_radius):
        return None
    q = p[inliers]
    dx, dy = q[:, 0] - circle[0], q[:, 1] - circle[1]
    dist_c = np.maximum(np.hypot(dx, dy), 1e-12)
    res = dist_c - circle[2]
    jac = np.column_stack([dx / dist_c, dy / dist_c, np.ones(len(q))])
    return CircleFit(
        cx=circle[0] + float(mean[0]),
        cy=circle[1] + float(mean[1]),
        r=circle[2],
        residual=float(np.sqrt(np.mean(res * res))),
        n_inliers=int(inliers.sum()),
        n_points=n,
        arc_deg=arc_coverage_deg(q, circle[:2], _station_groups(vp, inliers)),
        r_se=_radius_se(jac, res),
        inliers=inliers,
    )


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
    viewpoint: Sequence[float] | np.ndarray | None = None,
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
        The scanner's (x, y), (N, 2) each point's own station, or None: as in
        :func:`fit_circle`, only points on the side of the axis that faces their scanner can
        be inliers.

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
    vp = _viewpoints(viewpoint, len(q), mean)
    if vp is not None:
        vx, vy = (vp[0], vp[1]) if vp.ndim == 1 else (vp[:, 0], vp[:, 1])

    def select(p: np.ndarray, width: float) -> np.ndarray:
        res, u, v, _ = _cyl_residuals(p, q, taper)
        if vp is None:
            return np.abs(res) < width
        # direction from the axis (at each point's height) to the scanner
        view = (vx - p[0] - p[-2] * q[:, 2], vy - p[1] - p[-1] * q[:, 2])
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
    return CylinderFit(
        cx=float(p[0] + mean[0]),
        cy=float(p[1] + mean[1]),
        r=float(p[2]),
        taper=float(p[3]) if taper else 0.0,
        lean=np.array([p[-2], p[-1]], dtype=np.float64),
        residual=float(np.sqrt(np.mean(res * res))),
        n_inliers=int(inliers.sum()),
        n_points=len(q),
        arc_deg=arc_coverage_deg(np.column_stack([u, v]), (0.0, 0.0), _station_groups(vp, inliers)),
        r_se=_radius_se(jac, res),
        inliers=inliers,
    )
