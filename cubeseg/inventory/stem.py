"""One stem's position, DBH and quality figures from its points (``docs/inventory.md``).

:func:`measure_stem` cuts slices of a stem's points along its lean at breast height (1.3 m
above the ground) and at the check heights, fits each with
:func:`cubeseg.inventory.fitting.fit_circle`, fits a tapered cylinder over them
(:func:`cubeseg.inventory.fitting.fit_cylinder`) and checks the fit (:data:`REASONS`): a DBH
is given only where it can be trusted. The settings and their defaults are
:data:`INVENTORY_DEFAULTS` (config ``inventory``), checked by :func:`check_settings`.

The scanner's position ``sxy`` is (2,) for a stem seen from one station, or (N, 2), each
point's own station, for a stem seen from several stations of a plot; every step that uses
it takes each point's own (:func:`_at` cuts it along with the points).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from cubeseg.errors import ConfigError
from cubeseg.inventory.fitting import CircleFit, CylinderFit, fit_circle, fit_cylinder

__all__ = [
    "INVENTORY_DEFAULTS",
    "METHODS",
    "REASONS",
    "check_settings",
    "measure_stem",
    "surface_centre",
]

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

_TAN_MAX_TILT = math.tan(math.radians(30.0))

#: A second column at breast height (a pole beside a stem) that ends this much lower than
#: the other is left out of the fits; points within its radius plus _COLUMN_MARGIN_M of its
#: axis are its own (``_shorter_column``).
_COLUMN_END_M = 1.0
_COLUMN_MARGIN_M = 0.05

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


def check_settings(settings: Mapping[str, Any]) -> dict[str, Any]:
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


def _at(sxy: np.ndarray, sel: np.ndarray) -> np.ndarray:
    """The scanner position(s) of the points ``sel``: the one (2,) scanner, or theirs."""
    return sxy if sxy.ndim == 1 else sxy[sel]


def _stations(sxy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct scanner positions (K, 2) of (N, 2) per-point ones, and each point's."""
    views, which = np.unique(sxy, axis=0, return_inverse=True)
    return views, which.ravel()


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
        viewpoint=_at(sxy, sel),
        seed=seed,
    )
    if out["fit"] is not None:
        out["xy"] = xy
        out["view"] = _at(sxy, sel)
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
    if _centre_in_front(fit, xy_inliers, scanner_xy):
        out.append("centre_in_front")
    lo, hi = (float(v) for v in s["dbh_range_m"])
    if not lo <= 2 * fit.r <= hi:
        out.append("implausible_dbh")
    if isinstance(fit, CylinderFit) and abs(fit.taper) > float(s["max_taper"]):
        out.append("implausible_taper")
    return out


def _centre_in_front(fit: CircleFit | CylinderFit, xy_inliers: np.ndarray, sxy: np.ndarray) -> bool:
    """Whether the centre is no farther from the scanner than the median inlier; with
    per-point stations, whether the median over the inliers of (the centre's distance from
    the point's station less the point's) is <= 0: one station, the same test."""
    if sxy.ndim == 1:
        centre_d = math.hypot(fit.cx - sxy[0], fit.cy - sxy[1])
        point_d = float(np.median(np.hypot(*(xy_inliers - sxy).T)))
        return centre_d <= point_d
    centre_d = np.hypot(fit.cx - sxy[:, 0], fit.cy - sxy[:, 1])
    point_d = np.hypot(*(xy_inliers - sxy).T)
    return float(np.median(centre_d - point_d)) <= 0


def _agree(d1: float, d2: float, tolerance: float) -> bool:
    return abs(d1 - d2) <= tolerance * max(d1, d2)


def _measure(
    xyz: np.ndarray,
    h: np.ndarray,
    sxy: np.ndarray,
    s: Mapping[str, Any],
    seed: int,
    first: tuple[np.ndarray, dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """DBH, axis and figures of one stem for given heights above ground (one pass).

    ``first``: the stem's lean and its breast-height slice fit when the caller has them for
    these points (:func:`_breast_height_slice`), else computed here."""
    bh = float(s["breast_height_m"])
    lean, main = _breast_height_slice(xyz, h, sxy, s, seed) if first is None else first
    heights = [bh] + [float(v) for v in s["check_heights_m"]]

    fits = []
    for i, hh in enumerate(heights):
        f = main if i == 0 else _slice_fit(xyz, h, hh, lean, sxy, s, seed + 7919 * i)
        f["problems"] = (
            ["too_few_points" if f["n"] < int(s["min_points"]) else "no_circle"]
            if f["fit"] is None
            else _problems(
                f["fit"], f["xy"][f["fit"].inliers], f["n"], _at(f["view"], f["fit"].inliers), s
            )
        )
        fits.append(f)
    result: dict[str, Any] = {"lean": lean, "fits": fits, "main": fits[0], "dbh": None}
    if s["method"] == "circle":
        result.update(_circle_result(fits, s))
    else:
        result.update(_cylinder_result(xyz, h, sxy, lean, fits, s))
    if result["fit"] is not None and not result["problems"]:
        result["dbh"] = 2 * result["fit"].r
    return result


def _circle_result(fits: list[dict[str, Any]], s: Mapping[str, Any]) -> dict[str, Any]:
    """``method: circle``: the breast-height slice's circle, checked against the others."""
    main = fits[0]
    fit, problems = main["fit"], list(main["problems"])
    if not problems:
        d = 2 * fit.r
        others = [f for f in fits[1:] if not f["problems"]]
        tol = float(s["max_slice_difference"])
        if others and not any(_agree(d, 2 * f["fit"].r, tol) for f in others):
            problems = ["inconsistent_slices"]
    centre = None if fit is None else np.array([fit.cx, fit.cy])
    return {"fit": fit, "problems": problems, "centre": centre}


def _cylinder_result(
    xyz: np.ndarray,
    h: np.ndarray,
    sxy: np.ndarray,
    lean: np.ndarray,
    fits: list[dict[str, Any]],
    s: Mapping[str, Any],
) -> dict[str, Any]:
    """``method: cylinder``: a cylinder over the slices, started from the best slice circle."""
    bh = float(s["breast_height_m"])
    main = fits[0]
    passing = [f for f in fits if not f["problems"]]
    with_circle = [f for f in fits if f["fit"] is not None]
    if not with_circle:
        n_core = max((f["n"] for f in fits), default=0)
        reason = (
            "too_few_points"
            if main["n"] < int(s["min_points"]) and n_core < int(s["min_points"])
            else "no_circle"
        )
        return {"fit": None, "problems": [reason], "centre": None}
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
        viewpoint=_at(sxy, sel),
    )
    if fit is None:
        return {"fit": None, "problems": ["no_circle"], "centre": None}
    out: dict[str, Any] = {"fit": fit, "centre": np.array([fit.cx, fit.cy])}
    out["problems"] = _cylinder_problems(fit, q, _at(sxy, sel), passing, s)
    if np.hypot(*fit.lean) < _TAN_MAX_TILT:
        out["lean"] = fit.lean
    return out


def _cylinder_problems(
    fit: CylinderFit,
    q: np.ndarray,
    sxy: np.ndarray,
    passing: list[dict[str, Any]],
    s: Mapping[str, Any],
) -> list[str]:
    """The checks a cylinder fails: :func:`_problems`, too few points near breast height,
    and no passing slice whose diameter agrees with the cylinder's at its height."""
    bh = float(s["breast_height_m"])
    qi = q[fit.inliers]
    xy_axis = qi[:, :2] - np.outer(qi[:, 2], fit.lean)
    problems = _problems(fit, xy_axis, len(q), _at(sxy, fit.inliers), s)
    third = max(int(s["min_points"]) // 3, 1)
    near = np.count_nonzero(np.abs(qi[:, 2]) <= float(s["max_slice_half_width_m"]))
    below, above = np.count_nonzero(qi[:, 2] < 0), np.count_nonzero(qi[:, 2] > 0)
    if near < int(s["min_points"]) and (below < third or above < third):
        problems.insert(0, "too_few_points")
    if not problems:
        tol = float(s["max_slice_difference"])
        d_at = [2 * (fit.r + fit.taper * (f["height"] - bh)) for f in passing]
        if passing and not any(
            _agree(d, 2 * f["fit"].r, tol) for d, f in zip(d_at, passing, strict=True)
        ):
            problems = ["inconsistent_slices"]
    return problems


def surface_centre(xy: np.ndarray, scanner_xy: Sequence[float] | np.ndarray) -> np.ndarray:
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
        Scanner position (2,), or (N, 2) each point's own station: then each station's
        points give their estimate and the estimates are averaged, weighted by the points.
    """
    xy = np.asarray(xy, dtype=np.float64)
    sxy = np.asarray(scanner_xy, dtype=np.float64)
    if sxy.ndim == 2:
        views, which = _stations(sxy[:, :2])
        counts = np.bincount(which, minlength=len(views))
        est = [surface_centre(xy[which == k], views[k]) for k in range(len(views))]
        return np.average(np.asarray(est), axis=0, weights=counts)
    c = xy.mean(axis=0)
    u = c - np.asarray(scanner_xy, dtype=np.float64)[:2]
    norm = math.hypot(*u)
    if len(xy) < 2 or norm == 0:
        return c
    return c + u / norm * (math.pi / 4) * _half_width(xy, scanner_xy)


def _half_width(xy: np.ndarray, scanner_xy: Sequence[float] | np.ndarray) -> float:
    """Half the width of the points across the line of sight (2nd to 98th percentile); with
    per-point stations the largest of the stations'."""
    sxy = np.asarray(scanner_xy, dtype=np.float64)
    if sxy.ndim == 2:
        views, which = _stations(sxy[:, :2])
        return max(_half_width(xy[which == k], views[k]) for k in range(len(views)))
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


def _local_base(
    xyz: np.ndarray,
    h: np.ndarray,
    sxy: np.ndarray,
    base_z: float,
    ground_xyz: np.ndarray | None,
    ground_tree: Any,
    s: Mapping[str, Any],
) -> float | None:
    """The local ground elevation at the stem's foot (``local_ground``), or None: then the
    terrain model's ``base_z``. Found from the stem's visible side at breast height; not
    trusted more than :data:`_MAX_GROUND_SHIFT_M` from the terrain model."""
    if not (s["local_ground"] and ground_tree is not None and ground_xyz is not None):
        return None
    bh = float(s["breast_height_m"])
    lean0 = _lean(xyz, h)
    sel = np.abs(h - bh) <= float(s["max_slice_half_width_m"])
    if not sel.any():
        sel = h <= float(h.min()) + 1.0
    pts = xyz[sel, :2] - np.outer(h[sel] - bh, lean0)
    base_xy = surface_centre(pts, _at(sxy, sel)) - lean0 * bh
    inner = min(_half_width(pts, _at(sxy, sel)), 1.0) + 0.15
    local = _local_ground(ground_xyz, ground_tree, base_xy, inner)
    if local is not None and abs(local - base_z) <= _MAX_GROUND_SHIFT_M:
        return local
    return None


def _column(xyz: np.ndarray, h: np.ndarray, fit: CircleFit, bh: float) -> tuple[np.ndarray, float]:
    """A column's points and how high it goes, from its breast-height circle.

    Its own lean comes from the points within its radius plus 5 cm of the vertical through
    the circle's centre (:func:`_lean`; the instance's lean mixes two columns); its points
    are those within that distance of its axis followed along the lean, and its top is the
    99th percentile of their heights (a few crown points above a pole do not lift it)."""
    reach = fit.r + _COLUMN_MARGIN_M
    centre = np.array([fit.cx, fit.cy])
    upright = np.hypot(*(xyz[:, :2] - centre).T) <= reach
    lean = _lean(xyz[upright], h[upright]) if upright.any() else np.zeros(2)
    near = np.hypot(*(xyz[:, :2] - centre - np.outer(h - bh, lean)).T) <= reach
    return near, (float(np.percentile(h[near], 99)) if near.any() else -math.inf)


def _breast_height_slice(
    xyz: np.ndarray, h: np.ndarray, sxy: np.ndarray, s: Mapping[str, Any], seed: int
) -> tuple[np.ndarray, dict[str, Any]]:
    """The stem's lean and the circle of its breast-height slice (:func:`_slice_fit`)."""
    lean = _lean(xyz, h)
    return lean, _slice_fit(xyz, h, float(s["breast_height_m"]), lean, sxy, s, seed)


def _shorter_column(
    xyz: np.ndarray, h: np.ndarray, first: dict[str, Any], s: Mapping[str, Any], seed: int
) -> np.ndarray | None:
    """The points of a second column beside the stem that ends lower, or None.

    A pole or a post a few decimetres from a stem can fall into the stem's instance (in a
    fused plot cloud their surfaces link). At breast height the slice then holds two
    circles, and RANSAC takes the one with more points, often the pole's. When the
    slice's points off its first circle hold a second circle (at least ``min_points``
    inliers and half of those points, not overlapping the first), the column that ends at
    least ``_COLUMN_END_M`` lower (:func:`_column`) is left out of the fits, up to
    half a metre above its top: a tree's stem goes on into its crown. ``first`` is the
    breast-height slice's fit (:func:`_breast_height_slice`).
    """
    bh = float(s["breast_height_m"])
    thr = float(s["inlier_threshold_m"])
    need = int(s["min_points"])
    a = first["fit"]
    if a is None:
        return None
    xy, view = first["xy"], first["view"]
    off = np.hypot(xy[:, 0] - a.cx, xy[:, 1] - a.cy) > a.r + 2 * thr
    n_off = int(np.count_nonzero(off))
    if n_off < max(need, 0.2 * len(xy)):
        return None
    b = fit_circle(
        xy[off],
        inlier_threshold=thr,
        iterations=int(s["ransac_iterations"]),
        max_radius=max(4.0 * float(s["dbh_range_m"][1]), 1.0),
        viewpoint=_at(view, off),
        seed=seed + 1,
    )
    if (
        b is None
        or b.n_inliers < max(need, 0.5 * n_off)
        or math.hypot(a.cx - b.cx, a.cy - b.cy) <= a.r + b.r
    ):
        return None
    cols = (_column(xyz, h, a, bh), _column(xyz, h, b, bh))
    low = int(np.argmin([top for _, top in cols]))
    if cols[1 - low][1] - cols[low][1] < _COLUMN_END_M:
        return None  # both go on (two stems) or neither ends clearly: fitted as they are
    near, top = cols[low]
    return near & (h <= top + 0.5)


def _breast_height_centre(
    xyz: np.ndarray, h: np.ndarray, sxy: np.ndarray, result: Mapping[str, Any], s: Mapping[str, Any]
) -> np.ndarray:
    """The stem's axis at breast height: the fit's centre when it is plausible, else the
    visible surface's (:func:`surface_centre`) at breast height or, with nothing there,
    of the lower stem followed up along the lean."""
    bh = float(s["breast_height_m"])
    lean = result["lean"]
    fit_ok = result["fit"] is not None and not {"implausible_dbh", "centre_in_front"} & set(
        result["problems"]
    )
    if result["centre"] is not None and fit_ok:
        return np.asarray(result["centre"])
    if "centroid" in result["main"]:
        sel = np.abs(h - bh) <= float(s["max_slice_half_width_m"])
        pts = xyz[sel, :2] - np.outer(h[sel] - bh, lean)
        return surface_centre(pts, _at(sxy, sel))
    # nothing at breast height: the lower stem's points, along the lean
    sel = h <= max(float(h.min()) + 1.0, bh)
    c_low = surface_centre(xyz[sel, :2] - np.outer(h[sel] - h[sel].mean(), lean), _at(sxy, sel))
    return c_low + lean * (bh - h[sel].mean())


def measure_stem(
    xyz: np.ndarray,
    height_m: np.ndarray,
    *,
    scanner_xy: Sequence[float] | np.ndarray = (0.0, 0.0),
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
        Horizontal scanner position in the same coordinates (for the visible-side rule of
        the fits, the check that the fitted centre lies behind the visible surface, the
        position without a fit and ``distance_m``); or (N, 2), the position of each point's
        own station, for a stem seen from several stations of a plot: each of those steps
        then takes each point's own station, and ``distance_m`` is from the nearest of
        them. Points all of one station give exactly the row of that station's (2,).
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
    s = check_settings(settings)
    xyz = np.asarray(xyz, dtype=np.float64)
    h = np.asarray(height_m, dtype=np.float64)
    sxy = _scanner_views(scanner_xy, len(xyz))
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
        row["distance_m"] = _distance(c, sxy)
        return row
    xyz, h, sxy = xyz[finite], h[finite], _at(sxy, finite)
    terrain = xyz[:, 2] - h  # the ground rule's terrain model under each point
    base_z = float(np.median(terrain[h <= max(float(h.min()), bh) + 0.5]))
    local = _local_base(xyz, h, sxy, base_z, ground_xyz, ground_tree, s)
    if local is not None:
        base_z = local
        h = xyz[:, 2] - base_z
    first = _breast_height_slice(xyz, h, sxy, s, seed)
    beside = _shorter_column(xyz, h, first[1], s, seed)
    if beside is not None:  # a pole or post beside the stem: left out of the fits
        keep = ~beside
        xyz, h, sxy = xyz[keep], h[keep], _at(sxy, keep)
        first = None  # other points: fitted again
    result = _measure(xyz, h, sxy, s, seed, first)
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
    c_bh = _breast_height_centre(xyz, h, sxy, result, s)
    base = c_bh - lean * bh
    row.update(
        x=float(c_bh[0]),
        y=float(c_bh[1]),
        z=base_z + bh,
        base_x=float(base[0]),
        base_y=float(base[1]),
        base_z=base_z,
        seen_height_m=float(h.max()),
        distance_m=_distance(c_bh, sxy),
    )
    return row


def _scanner_views(scanner_xy: Sequence[float] | np.ndarray, n: int) -> np.ndarray:
    """``scanner_xy`` as (2,), or (N, 2) per point when the points are of several stations."""
    sxy = np.asarray(scanner_xy, dtype=np.float64)
    if sxy.ndim == 1:
        return sxy[:2]
    if sxy.ndim != 2 or sxy.shape[0] != n or sxy.shape[1] < 2:
        raise ValueError(
            f"scanner_xy has shape {sxy.shape}; expected (2,), the scanner, or ({n}, 2), "
            "the station of each of the stem's points"
        )
    sxy = sxy[:, :2]
    if n and (sxy == sxy[0]).all():
        return sxy[0].copy()  # one station: exactly its single-scan measurement
    return sxy


def _distance(c: np.ndarray, sxy: np.ndarray) -> float:
    """Horizontal distance of ``c`` from the scanner, or from the nearest of the stations."""
    if sxy.ndim == 1:
        return float(math.hypot(c[0] - sxy[0], c[1] - sxy[1]))
    views, _ = _stations(sxy)
    return float(np.hypot(views[:, 0] - c[0], views[:, 1] - c[1]).min())
