"""Test-only helpers for the inventory tests: stems seen from one or several stations.

:func:`station_plot` scans vertical stems (circles of known radius) from stations as a
terrestrial scanner does: rays at a fixed angular step from each station, each stopping at
the near surface of the first stem it meets, with range noise along the ray; a station
therefore sees only the side of a stem that faces it. Each station's points are then moved
by its own small registration error (a shift and a turn about the station), as when several
registered scans of one plot are concatenated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: The four corners of a 14 m square around the origin: the stations of the test plots.
SQUARE_STATIONS = np.array([[-7.0, -7.0], [7.0, 7.0], [7.0, -7.0], [-7.0, 7.0]])


@dataclass(frozen=True)
class StationPlot:
    """Stem points of a plot and the truth.

    ``xyz`` (M, 3), ``height`` (M,) above the flat ground at z = 0, ``instance`` (M,) the
    stem of each point (1..T), ``station`` (M,) the index of the station that saw it,
    ``scanners_xy`` (S, 2) the stations; ``centres`` (T, 2) and ``dbh`` (T,) the truth.
    """

    xyz: np.ndarray
    height: np.ndarray
    instance: np.ndarray
    station: np.ndarray
    scanners_xy: np.ndarray
    centres: np.ndarray
    dbh: np.ndarray


def _scan_stem(
    rng: np.random.Generator,
    station: np.ndarray,
    centre: np.ndarray,
    r: float,
    *,
    step_deg: float,
    noise_m: float,
    keep: tuple[float, float],
    ellipse: tuple[float, float] | None = None,
) -> np.ndarray:
    """Points (K, 3) of one stem (0.5-3 m above the ground) as one station's rays meet it.

    ``keep`` is the part of the stem's width the station sees, as fractions from its left
    to its right silhouette ((0, 1): all of it; (0.8, 1): a sliver beside an occluder).
    ``ellipse`` (e, angle): an elliptic cross-section of semi-axes ``r (1 + e / 2)`` along
    ``angle`` (radians) and ``r (1 - e / 2)`` across it (mean diameter ``2 r``).
    """
    to_c = centre - station
    d = math.hypot(*to_c)
    az0 = math.atan2(to_c[1], to_c[0])
    step = math.radians(step_deg)
    if ellipse is None:
        half = math.asin(min(r / d, 1.0))
        az = np.arange(-half, half, step) + rng.uniform(0, step)
        frac = (az + half) / (2 * half)
        az = az[(frac >= keep[0]) & (frac <= keep[1])]
        # range of the near surface along each ray: d cos(a) - sqrt(r^2 - d^2 sin^2(a))
        rng_m = d * np.cos(az) - np.sqrt(np.maximum(r * r - (d * np.sin(az)) ** 2, 0.0))
    else:
        az, rng_m = _ellipse_hits(rng, station, centre, r, ellipse, az0, step, keep)
    # vertical: the same angular step at the stem's distance
    rows = np.arange(0.5, 3.0, d * step) + rng.uniform(0, d * step)
    n = len(az) * len(rows)
    ray = np.repeat(az0 + az, len(rows))
    dist = np.repeat(rng_m, len(rows)) + rng.normal(0, noise_m, n)
    xy = station + dist[:, None] * np.column_stack([np.cos(ray), np.sin(ray)])
    return np.column_stack([xy, np.tile(rows, len(az))])


def _ellipse_hits(
    rng: np.random.Generator,
    station: np.ndarray,
    centre: np.ndarray,
    r: float,
    ellipse: tuple[float, float],
    az0: float,
    step: float,
    keep: tuple[float, float],
) -> tuple[np.ndarray, np.ndarray]:
    """Azimuths (relative to ``az0``) of the rays that meet an elliptic stem, and ranges."""
    e, angle = ellipse
    a, b = r * (1 + e / 2), r * (1 - e / 2)
    d = math.hypot(*(centre - station))
    half = math.asin(min(a / d, 1.0))
    az = np.arange(-half, half, step) + rng.uniform(0, step)
    ca, sa = math.cos(angle), math.sin(angle)
    px, py = (station - centre) @ np.array([[ca, -sa], [sa, ca]])  # in the ellipse's axes
    ux, uy = (
        np.cos(az0 + az) * ca + np.sin(az0 + az) * sa,
        -np.cos(az0 + az) * sa + np.sin(az0 + az) * ca,
    )
    qa = ux**2 / a**2 + uy**2 / b**2
    qb = 2 * (px * ux / a**2 + py * uy / b**2)
    qc = px**2 / a**2 + py**2 / b**2 - 1
    disc = qb**2 - 4 * qa * qc
    hit = disc >= 0
    az, t = az[hit], (-qb[hit] - np.sqrt(disc[hit])) / (2 * qa[hit])
    frac = (az - az.min()) / max(np.ptp(az), 1e-12) if len(az) else az
    sel = (frac >= keep[0]) & (frac <= keep[1])
    return az[sel], t[sel]


def _register(
    rng: np.random.Generator, xyz: np.ndarray, station: np.ndarray, shift_m: float, turn_deg: float
) -> np.ndarray:
    """A station's points moved by its registration error: a turn about the station and a
    horizontal shift of ``shift_m`` in a random direction."""
    a = math.radians(rng.choice([-1.0, 1.0]) * turn_deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    t = rng.uniform(0, 2 * math.pi)
    out = xyz.copy()
    out[:, :2] = station + (xyz[:, :2] - station) @ rot.T
    out[:, :2] += shift_m * np.array([math.cos(t), math.sin(t)])
    return out


def station_plot(
    rng: np.random.Generator,
    stations_xy: np.ndarray,
    *,
    n_stems: int = 20,
    spread_m: float = 4.0,
    dbh_range: tuple[float, float] = (0.1, 0.6),
    step_deg: float = 0.2,
    noise_m: float = 0.004,
    registration: tuple[float, float] = (0.003, 0.003),
    hidden: float = 0.0,
    ellipticity: float = 0.0,
) -> StationPlot:
    """Stems within ``spread_m`` of the origin, seen from every station of ``stations_xy``.

    ``registration`` is each station's (shift in m, turn in degrees); ``hidden`` the chance
    that a station sees a stem only as a sliver (the last 15 % of its width, beside an
    occluder in front of it); ``ellipticity`` e > 0 gives each stem an elliptic
    cross-section (axes ``(1 +- e / 2) dbh``, turned at random; ``dbh`` their mean). The stems do not hide each other: they stand at least 1 m
    apart, and each station's rays are cast at each stem alone.
    """
    centres: list[np.ndarray] = []
    while len(centres) < n_stems:
        c = rng.uniform(-spread_m, spread_m, 2)
        if all(math.hypot(*(c - o)) >= 1.0 for o in centres):
            centres.append(c)
    dbh = rng.uniform(*dbh_range, n_stems)
    turns = rng.uniform(0, np.pi, n_stems) if ellipticity > 0 else np.zeros(n_stems)
    parts: dict[str, list[np.ndarray]] = {"xyz": [], "inst": [], "st": []}
    for k, station in enumerate(np.asarray(stations_xy, dtype=np.float64)):
        for t, (c, dd) in enumerate(zip(centres, dbh, strict=True)):
            keep = (0.85, 1.0) if rng.random() < hidden else (0.0, 1.0)
            ell = (ellipticity, turns[t]) if ellipticity > 0 else None
            p = _scan_stem(
                rng, station, c, dd / 2, step_deg=step_deg, noise_m=noise_m, keep=keep, ellipse=ell
            )
            p = _register(rng, p, station, *registration)
            parts["xyz"].append(p)
            parts["inst"].append(np.full(len(p), t + 1, np.int64))
            parts["st"].append(np.full(len(p), k, np.uint8))
    xyz = np.concatenate(parts["xyz"])
    return StationPlot(
        xyz=xyz,
        height=xyz[:, 2].copy(),
        instance=np.concatenate(parts["inst"]),
        station=np.concatenate(parts["st"]),
        scanners_xy=np.asarray(stations_xy, dtype=np.float64),
        centres=np.asarray(centres),
        dbh=dbh,
    )


def errors(table, plot: StationPlot) -> dict[str, float]:
    """DBH share, DBH RMSE (cm) and position RMSE (cm, of the rows with a DBH) of an
    inventory table of ``plot`` (rows by ``tree_id`` = stem number)."""
    t = table.set_index("tree_id").reindex(np.arange(1, len(plot.dbh) + 1))
    has = np.isfinite(t["dbh_m"].to_numpy())
    d_err = t["dbh_m"].to_numpy()[has] - plot.dbh[has]
    p_err = np.hypot(*(t[["x", "y"]].to_numpy()[has] - plot.centres[has]).T)
    return {
        "share": float(has.mean()),
        "dbh_rmse_cm": float(100 * np.sqrt(np.mean(d_err**2))) if has.any() else math.nan,
        "dbh_bias_cm": float(100 * np.mean(d_err)) if has.any() else math.nan,
        "position_rmse_cm": float(100 * np.sqrt(np.mean(p_err**2))) if has.any() else math.nan,
    }
