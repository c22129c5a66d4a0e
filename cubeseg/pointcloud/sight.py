"""Line-of-sight tests of the 3D refinement (:mod:`cubeseg.pointcloud.refine`).

A scan's valid points binned by direction from the scanner (:class:`_SightIndex`, built once
per scan) answer two questions about a stem's axis: how much of the line of sight to it
below its lowest piece is hidden by nearer points (:func:`occluded_below`: a foot behind
something), and how much of it above its highest piece was seen through
(:func:`open_above`: a pole's top in free space). :func:`line_of_sight` is the shared count.
The same index finds the points around a stem's axis above its labels
(:func:`column_end`: how far the column goes on, and whether it stands free there).

A cloud of several registered scans of one plot (one frame) names its scanners and the
station of each point in :class:`Stations`; each station then has its own index, of its
own points from its own origin (its points are what it saw), and the two tests combine
the stations' answers sample by sample (see :func:`occluded_below` and :func:`open_above`).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from cubeseg import kernels
from cubeseg.memory import trim
from cubeseg.pointcloud.arrays import finite_rows, grouped, in_threads

__all__ = ["Stations", "column_end", "line_of_sight", "occluded_below", "open_above"]

#: Points per block where a whole-scan pass needs temporaries (bounds their memory).
_BLOCK = 1 << 20
#: Candidate points (estimated) per batch of samples of the line-of-sight test (bounds its
#: memory: about 100 bytes each).
_SIGHT_POINTS = 1 << 21
#: Size (radians of azimuth and of elevation) of the direction cells of the line-of-sight
#: index: about a quarter of a degree.
_SIGHT_CELL = 2 * np.pi / 1440


@dataclass(frozen=True, eq=False)
class Stations:
    """The scanner stations of a cloud of several registered scans of one plot.

    Attributes
    ----------
    origins
        ``(S, 3)`` float64, S >= 1: each station's scanner position in the cloud's
        coordinates (the plot frame).
    index
        ``(N,)`` integers in ``0 .. S - 1``: the station whose scan each point comes from
        (uint8 is enough for up to 256 stations; the array is not copied).

    A bad shape, a non-finite origin, an index that is not of integers or one outside
    ``0 .. S - 1`` raises ValueError; that ``index`` has one entry per point of the cloud
    is checked where the cloud is given (:func:`cubeseg.pointcloud.refine.refine_stems`).

    Example
    -------
    >>> import numpy as np
    >>> st = Stations(origins=[[0, 0, 1.5], [12, 0, 1.4]], index=np.array([0, 0, 1], np.uint8))
    >>> st.n_stations
    2
    """

    origins: np.ndarray
    index: np.ndarray

    def __post_init__(self) -> None:
        try:
            origins = np.array(self.origins, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(
                f"Stations: origins are not numbers ({e}): expected an (S, 3) array of "
                "scanner positions (x, y, z), one row per station"
            ) from None
        if origins.ndim != 2 or origins.shape[1] != 3 or origins.shape[0] == 0:
            raise ValueError(
                f"Stations: origins of shape {origins.shape}: expected (S, 3) with S >= 1, "
                "one scanner position (x, y, z) per station"
            )
        bad = np.flatnonzero(~np.isfinite(origins).all(axis=1))
        if bad.size:
            raise ValueError(
                f"Stations: the origin of station {int(bad[0])} is {origins[bad[0]].tolist()}: "
                "expected finite coordinates"
            )
        index = np.asarray(self.index)
        if index.ndim != 1 or not np.issubdtype(index.dtype, np.integer):
            raise ValueError(
                f"Stations: index of shape {index.shape} and dtype {index.dtype}: expected a "
                "1-D array of integers, the station (0 .. S - 1) of each point, e.g. uint8"
            )
        n = origins.shape[0]
        if index.size:
            lo, hi = int(index.min()), int(index.max())
            if lo < 0 or hi >= n:
                raise ValueError(
                    f"Stations: index holds station {lo if lo < 0 else hi}: expected "
                    f"0 .. {n - 1}, one of the {n} origins (add its origin, or renumber)"
                )
        object.__setattr__(self, "origins", origins)
        object.__setattr__(self, "index", index)

    @property
    def n_stations(self) -> int:
        return int(self.origins.shape[0])

    def check_points(self, n_points: int) -> None:
        """ValueError unless ``index`` has one entry per point of a cloud of ``n_points``."""
        if self.index.shape[0] != n_points:
            raise ValueError(
                f"Stations: index has {self.index.shape[0]} entries for a cloud of {n_points} "
                "points: expected one station per point, in the cloud's order"
            )


def _axis_samples(
    centroid: np.ndarray, axis: np.ndarray, z_from: np.ndarray, z_to: np.ndarray, step_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step_m`` of height along each piece's axis, from ``z_from`` to ``z_to``.

    Returns ``(S, 3)`` sample points and ``(S,)`` the index of the piece of each."""
    samples: list[np.ndarray] = []
    owner: list[np.ndarray] = []
    for i in range(centroid.shape[0]):
        lo, hi = z_from[i], z_to[i]
        if not (np.isfinite(lo) and np.isfinite(hi)):
            continue
        n = int(np.floor(abs(hi - lo) / step_m + 1e-9)) + 1
        z = lo + np.sign(hi - lo) * step_m * np.arange(n)
        a = axis[i] / max(axis[i][2], 1e-6)
        samples.append(centroid[i] + np.outer(z - centroid[i][2], a))
        owner.append(np.full(n, i))
    if not samples:
        return np.empty((0, 3)), np.empty(0, dtype=np.int64)
    return np.concatenate(samples), np.concatenate(owner)


@dataclass(frozen=True)
class _SightIndex:
    """A scan's valid points binned by direction from the scanner (built once per scan for the
    line-of-sight tests), and the elevation of its highest return.

    The directions are cut into cells of ``cell`` radians of azimuth by ``cell`` of
    elevation; ``order`` lists the valid points cell by cell (azimuth cell major, elevation
    cell minor, scan order within a cell), so the points of one azimuth cell and a range of
    elevation cells are one contiguous run of ``order``. The points themselves are not
    copied: ``order`` indexes the scan's ``xyz``."""

    origin: np.ndarray
    xyz: np.ndarray  # (N, 3) the scan's points (not a copy)
    order: np.ndarray  # (M,) indices into xyz of its M valid points, by cell
    start: np.ndarray  # (n_az * n_el + 1,) position in order of each cell's first point
    n_az: int
    n_el: int
    top_elevation: float  # radians; 0 for an empty scan

    @property
    def cell(self) -> float:
        return 2 * np.pi / self.n_az

    @classmethod
    def build(
        cls,
        xyz: np.ndarray,
        origin: Any,
        finite: np.ndarray | None = None,
        station: tuple[np.ndarray, int] | None = None,
    ) -> _SightIndex:
        """The index of ``xyz``'s points with finite coordinates (``finite``, when known:
        :func:`cubeseg.pointcloud.arrays.finite_rows` of ``xyz``); with ``station``
        ``(index, s)``, of those of station ``s`` only (``index[i] == s``, see
        :class:`Stations`), ``origin`` being that station's."""
        o = np.asarray(origin, dtype=np.float64)
        n = xyz.shape[0]
        n_az = int(round(2 * np.pi / _SIGHT_CELL))
        n_el = n_az // 2 + 1
        cell = 2 * np.pi / n_az
        top = -np.inf

        def blocks() -> Iterator[tuple[np.ndarray, np.ndarray]]:
            nonlocal top  # the highest elevation, on the way
            for idx, key, el in cls._cells(xyz, o, (cell, n_az, n_el), finite, station):
                top = max(top, float(np.max(el)))
                yield idx, key

        # cell by cell, scan order within a cell; 4 bytes per point (the cells not kept)
        order, start = grouped(blocks, n_az * n_el, np.int32 if n < 2**31 else np.int64)
        return cls(o, xyz, order, start, n_az, n_el, float(top) if order.size else 0.0)

    @classmethod
    def _cells(
        cls,
        xyz: np.ndarray,
        origin: np.ndarray,
        cells: tuple[float, int, int],
        finite: np.ndarray | None,
        station: tuple[np.ndarray, int] | None,
    ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per block of the scan: its points with finite coordinates (of ``station`` only,
        when given; indices), their direction cells (``cells``: size, azimuth and elevation
        counts) and their elevations; blocks computed on the kernels' threads."""
        cell, n_az, n_el = cells

        def one(s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            ok = finite_rows(xyz[s : s + _BLOCK]) if finite is None else finite[s : s + _BLOCK]
            if station is not None:
                ok = ok & (station[0][s : s + _BLOCK] == station[1])
            idx = s + np.flatnonzero(ok)
            a, e = _directions(cls._relative(xyz, idx, origin))
            return idx, _cell_of(a, e, cell, n_az, n_el), e

        starts = range(0, xyz.shape[0], _BLOCK)
        for idx, key, e in in_threads(one, starts, kernels.get_num_threads()):
            if idx.size:
                yield idx, key, e

    @staticmethod
    def _relative(xyz: np.ndarray, idx: np.ndarray, origin: np.ndarray) -> np.ndarray:
        rel = xyz[idx]
        if np.any(origin != 0):  # x - 0.0 is x (also -0.0): skip the subtraction then
            rel -= origin
        return rel

    def runs(
        self, az: np.ndarray, el: np.ndarray, az_half: np.ndarray, el_half: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The points in the cells that the box of each direction ``(az, el)`` +-
        ``(az_half, el_half)`` overlaps (azimuth wrapping around; ``az_half >= pi``: all of
        it), as runs of ``order``: ``(query, first, length)`` per run."""
        cell, n_az, n_el = self.cell, self.n_az, self.n_el
        full = az_half >= np.pi
        a0 = np.where(full, 0, np.floor((az - az_half + np.pi) / cell)).astype(np.int64)
        a1 = np.where(full, n_az - 1, np.floor((az + az_half + np.pi) / cell)).astype(np.int64)
        n_a = np.minimum(a1 - a0 + 1, n_az)
        e0 = np.clip(np.floor((el - el_half + np.pi / 2) / cell), 0, n_el - 1).astype(np.int64)
        e1 = np.clip(np.floor((el + el_half + np.pi / 2) / cell), 0, n_el - 1).astype(np.int64)
        q = np.repeat(np.arange(az.size), n_a)  # one run per (query, azimuth cell)
        first = np.repeat(np.cumsum(n_a) - n_a, n_a)
        a = (np.repeat(a0, n_a) + np.arange(q.size) - first) % n_az
        lo = self.start[a * n_el + e0[q]]
        length = self.start[a * n_el + e1[q] + 1] - lo
        keep = length > 0
        return q[keep], lo[keep], length[keep]

    def points_of(self, lo: np.ndarray, length: np.ndarray) -> np.ndarray:
        """The indices into ``xyz`` of the points of the runs ``(lo, length)`` of ``order``."""
        run_first = np.repeat(np.cumsum(length) - length, length)
        return self.order[np.repeat(lo, length) + (np.arange(int(length.sum())) - run_first)]


def _directions(rel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth and elevation (radians) of points relative to the scanner."""
    return np.arctan2(rel[:, 1], rel[:, 0]), np.arctan2(rel[:, 2], np.hypot(rel[:, 0], rel[:, 1]))


def _cell_of(az: np.ndarray, el: np.ndarray, cell: float, n_az: int, n_el: int) -> np.ndarray:
    """The direction cell of each azimuth / elevation (``az_cell * n_el + el_cell``)."""
    a = np.clip(np.floor((az + np.pi) / cell), 0, n_az - 1).astype(np.int32)
    e = np.clip(np.floor((el + np.pi / 2) / cell), 0, n_el - 1).astype(np.int32)
    return a * np.int32(n_el) + e


def line_of_sight(
    xyz: np.ndarray | _SightIndex,
    samples: np.ndarray,
    *,
    origin: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
    half_width_m: float = 0.1,
    margin_m: float = 0.5,
    min_half_angle: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """What the scanner saw along its line of sight to each sample point.

    Scan points within ``half_width_m`` of the line (at the sample's range) are looked
    at: those whose direction from the scanner lies within ``theta = half_width_m / range``
    of the sample's (chord of the unit directions at most ``2 sin(theta / 2)``), and at
    least ``min_half_angle`` radians (a line narrower than the scan's spacing between
    points would pass between them: seen through where a surface is). Returns two
    ``(S,)`` bool arrays: ``hidden`` (such a point lies at least ``margin_m`` nearer than
    the sample: something in front hides it) and ``surface`` (one lies within ``margin_m``
    of the sample's range: there is a surface there). A sample that is neither was seen
    through: the ray passed it (or returned nothing).

    Cost and memory: the points are binned by direction once per scan (``_SightIndex``: 12
    bytes per point, one sort that is fast on a scan's column order; pass a prebuilt index
    as ``xyz``, then ``origin`` is the index's); each sample then looks only at the points
    of the direction cells its cone overlaps, in batches of samples of at most
    ``_SIGHT_POINTS`` candidates (one sample at least), so memory is bounded whatever the
    scan's size.
    """
    index = xyz if isinstance(xyz, _SightIndex) else _SightIndex.build(xyz, origin)
    s = samples - index.origin
    hidden = np.zeros(s.shape[0], dtype=bool)
    surface = np.zeros(s.shape[0], dtype=bool)
    if s.shape[0] == 0 or index.order.size == 0:
        return hidden, surface
    rng = np.linalg.norm(s, axis=1)
    theta = np.maximum(half_width_m / np.maximum(rng, 1e-6), min_half_angle)
    az_s, el_s = _directions(s)
    # The cone's azimuth span: theta / cos(elevation) at most (twice that is taken), all
    # azimuths where the cone reaches a pole.
    cos_el = np.hypot(s[:, 0], s[:, 1]) / np.maximum(rng, 1e-9)
    az_half = np.minimum(2.0 * theta / np.maximum(cos_el, 1e-3), np.pi)
    az_half[np.abs(el_s) + 2.0 * theta >= np.pi / 2] = np.pi
    el_half = theta * (1.0 + 1e-6) + 1e-12  # elevations differ by at most the angle
    unit = s / np.maximum(rng, 1e-9)[:, None]
    r2 = (2 * np.sin(theta / 2)) ** 2
    # Batches of samples (by azimuth) of at most _SIGHT_POINTS candidates (one at least).
    q, _, length = index.runs(az_s, el_s, az_half, el_half)
    size = np.bincount(q, weights=length, minlength=s.shape[0]).astype(np.int64)
    by_az = np.argsort(az_s, kind="stable")
    for group in _batches(by_az, size[by_az], _SIGHT_POINTS):
        q, lo, length = index.runs(az_s[group], el_s[group], az_half[group], el_half[group])
        if q.size == 0:
            continue
        owner, point = np.repeat(q, length), index.points_of(lo, length)
        rel = index._relative(index.xyz, point, index.origin)
        prange = np.linalg.norm(rel, axis=1)
        d = rel / np.maximum(prange, 1e-9)[:, None]
        d -= unit[group][owner]
        d *= d
        hit = (d[:, 0] + d[:, 1]) + d[:, 2] <= r2[group][owner]
        del d, rel
        who, r = owner[hit], prange[hit]
        rg = rng[group][who]
        hidden[group] = np.bincount(who[r < rg - margin_m], minlength=group.size) > 0
        surface[group] = np.bincount(who[np.abs(r - rg) <= margin_m], minlength=group.size) > 0
    return hidden, surface


def _batches(by_az: np.ndarray, size: np.ndarray, budget: int) -> Iterator[np.ndarray]:
    """Consecutive runs of ``by_az`` whose ``size`` sums to at most ``budget`` (one at least)."""
    total = np.cumsum(size)
    start = 0
    while start < by_az.size:
        base = int(total[start - 1]) if start else 0
        stop = max(int(np.searchsorted(total, base + budget, side="right")), start + 1)
        yield by_az[start:stop]
        start = stop


#: What the line-of-sight tests look through: a scan's points (its index is built), one
#: prebuilt index, or one index per station of a multi-station cloud.
Sight = np.ndarray | _SightIndex | Sequence[_SightIndex]


def _sight_indices(xyz: Sight, origin: Any) -> list[_SightIndex]:
    """The indices to look through: one (built here for a scan's points, from ``origin``)
    or one per station; a station without a valid point saw nothing, tells nothing, and is
    left out (unless no station has a point: then the tests read as on an empty scan)."""
    if isinstance(xyz, _SightIndex):
        return [xyz]
    if isinstance(xyz, np.ndarray):
        return [_SightIndex.build(xyz, origin)]
    indices = list(xyz)
    if not indices or not all(isinstance(i, _SightIndex) for i in indices):
        raise TypeError(
            "line-of-sight test: expected a scan's (N, 3) points, a _SightIndex or a non-empty "
            f"sequence of them (one per station), got {type(xyz).__name__}"
        )
    return [i for i in indices if i.order.size] or indices[:1]


def _hidden_from_all(indices: list[_SightIndex], samples: np.ndarray) -> np.ndarray:
    """``(S,)`` bool: the samples hidden by nearer points from every station (a station
    that looked there and saw nothing nearer shows the place is not hidden). A station is
    asked only about the samples that every station before it found hidden."""
    hidden = np.ones(samples.shape[0], dtype=bool)
    for index in indices:
        still = np.flatnonzero(hidden)
        if still.size == 0:
            break
        hidden[still], _ = line_of_sight(index, samples[still])
    return hidden


def _in_view(index: _SightIndex, samples: np.ndarray) -> np.ndarray:
    """``(S,)`` bool: the samples below the station's highest return less 1 degree (above
    it no ray was sent: the scanner's field of view ends, nothing there is known)."""
    s = samples - index.origin
    return np.arctan2(s[:, 2], np.hypot(s[:, 0], s[:, 1])) < index.top_elevation - np.radians(1.0)


def _seen_through(
    indices: list[_SightIndex],
    samples: np.ndarray,
    half_width_m: float,
    min_half_angle: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """``(S,)`` bool each: the samples seen through (by one station at least, in its field
    of view, neither hidden from it nor on a surface, while no station has a surface
    there) and the samples known (in the field of view of one station at least). A
    station's line of sight is tested only where no station before it found a surface."""
    n = samples.shape[0]
    through, known, surface = (np.zeros(n, dtype=bool) for _ in range(3))
    for index in indices:
        view = _in_view(index, samples)
        known |= view
        open_ = np.flatnonzero(~surface)
        if open_.size == 0:
            continue
        hidden, surface[open_] = line_of_sight(
            index, samples[open_], half_width_m=half_width_m, min_half_angle=min_half_angle
        )
        through[open_] |= view[open_] & ~hidden & ~surface[open_]
    return through & ~surface, known


def occluded_below(
    xyz: Sight,
    centroid: np.ndarray,
    axis: np.ndarray,
    z_min: np.ndarray,
    base_height_m: np.ndarray,
    *,
    origin: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
    step_m: float = 0.5,
    min_height_m: float = 0.5,
) -> np.ndarray:
    """Share of each stem piece's unseen lower part that something nearer hides.

    A stem seen only from some height up is a stem when the scanner could not see its
    lower part: every ``step_m`` along the piece's axis, from ``step_m`` below its lowest
    point down to ``min_height_m`` above the ground (which lies ``base_height_m`` below
    ``z_min``), the line of sight from ``origin`` is tested (:func:`line_of_sight`).
    Returns ``(K,)`` shares in [0, 1]; NaN for a piece with no sample (its base is
    already near the ground, or its height above ground is unknown).

    ``xyz`` is a scan's points (its index is built from ``origin``), a prebuilt
    ``_SightIndex``, or a sequence of them, one per station of a multi-station cloud
    (:class:`Stations`; each index holds its station's points, from its origin; ``origin``
    is then unused). With several stations a sample counts as hidden only when it is
    hidden from every station: one that looked there and saw nothing nearer shows that the
    foot is not hidden, merely missing. Stations without a point are left out.
    """
    k = centroid.shape[0]
    share = np.full(k, np.nan)
    top = z_min - step_m
    bottom = z_min - base_height_m + min_height_m
    ok = np.isfinite(top) & np.isfinite(bottom) & (top >= bottom)
    if not ok.any():
        return share
    indices = _sight_indices(xyz, origin)
    idx = np.flatnonzero(ok)
    samples, who = _axis_samples(centroid[idx], axis[idx], top[idx], bottom[idx], step_m)
    hidden = _hidden_from_all(indices, samples)
    n_s = np.bincount(who, minlength=idx.size)
    n_h = np.bincount(who, weights=hidden, minlength=idx.size)
    share[idx] = n_h / np.maximum(n_s, 1)
    return share


def open_above(
    xyz: Sight,
    centroid: np.ndarray,
    axis: np.ndarray,
    z_max: np.ndarray,
    *,
    origin: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
    step_m: float = 0.5,
    reach_m: float = 2.0,
    half_width_m: float = 0.15,
    min_known: int | None = None,
    min_half_angle: float = 0.0,
) -> np.ndarray:
    """Share of each piece's axis above its top that the scanner saw through.

    A tree's stem goes on above what the network labelled (its upper stem, its crown);
    a pole, a post or a stump ends in free space. Every ``step_m`` along the axis, from
    ``step_m`` to ``reach_m`` above ``z_max``, the line of sight is tested
    (:func:`line_of_sight`, points within ``half_width_m`` of it); a sample neither
    hidden nor on a surface was seen through. The width covers a stem's cross-section
    around an axis that is off by up to a stem radius: where a nearer stem hides part of
    a stem, its visible part, and so its axis, lies to one side, and a narrower line of
    sight passes beside both stems (docs/refinement.md).
    Samples above the scan's highest return (beyond the scanner's field of view, less
    1 degree) are not counted. Returns ``(K,)`` shares in [0, 1], NaN where fewer than
    two samples, or fewer than half of them, are within the field of view (such a stem
    is kept: too little of it can be judged); with ``min_known``, where fewer than that
    many are (a top just under the field of view's edge, looked at in fine steps).
    ``min_half_angle``: the line of sight's least half-width in radians
    (:func:`line_of_sight`).

    ``xyz`` is as for :func:`occluded_below`: a scan's points, an index, or one index per
    station. With several stations a sample is seen through when at least one station saw
    through it (within its field of view, neither hidden from it nor on a surface) and no
    station has a surface there; it is known (counted) when it lies within the field of
    view of at least one station. Stations without a point are left out.
    """
    indices = _sight_indices(xyz, origin)
    samples, who = _axis_samples(centroid, axis, z_max + step_m, z_max + reach_m, step_m)
    through, known = _seen_through(indices, samples, half_width_m, min_half_angle)
    k = centroid.shape[0]
    n_s = np.bincount(who, weights=known, minlength=k)
    n_t = np.bincount(who, weights=through, minlength=k)
    share = np.full(k, np.nan)
    # Judge only where at least half of the samples, and two, lie within the field of view.
    n_all = np.bincount(who, minlength=k)
    has = (n_s >= 2) & (2 * n_s >= n_all) if min_known is None else n_s >= min_known
    share[has] = n_t[has] / n_s[has]
    return share


def column_end(
    xyz: Sight,
    centroid: np.ndarray,
    axis: np.ndarray,
    z_top: np.ndarray,
    radius_m: np.ndarray,
    *,
    origin: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
    reach_m: float = 3.0,
    gap_m: float = 0.3,
    core_m: float = 0.1,
    shell_m: float = 0.5,
    max_shell_share: float = 0.1,
    stage_m: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """Where each stem's column ends above ``z_top`` among all the cloud's points, and
    whether it stands free there.

    The network labels only what its faces saw (the four horizontal faces end at 45
    degrees of elevation): a pole near the scanner is labelled up to that edge, and its
    top, higher up, was scanned but never judged. From ``z_top`` the column is followed
    up its axis through every point within ``radius_m + core_m`` of it, each within
    ``gap_m`` above the last, at most ``reach_m`` up. It stands free when, in every
    ``stage_m`` of the followed part, the points in the shell ``shell_m`` wider around it
    are at most ``max_shell_share`` of the column's own: a tree's stem runs into its
    crown's foliage, a pole into free space. A column is followed a stage at a time, and
    one that does not stand free in a stage is not followed further (the cost: the points
    around the columns' first stage, and around the free ones' further stages).

    ``xyz`` is as for :func:`occluded_below` (a scan's points, an index, or one per
    station). Returns ``(K,)`` the height (z) the column reaches (``z_top`` where no
    point follows) and ``(K,)`` bool, free (False where no point follows).
    """
    indices = _sight_indices(xyz, origin)
    k = centroid.shape[0]
    end = np.asarray(z_top, dtype=np.float64).copy()
    free = np.ones(k, dtype=bool)
    followed = np.zeros(k, dtype=bool)
    a = axis / np.maximum(axis[:, 2:3], 1e-6)  # unit height along the axis
    radius = np.asarray(radius_m, dtype=np.float64)
    limit = end + reach_m
    alive = np.arange(k)
    while alive.size:
        lo = end[alive]
        hi = np.minimum(lo + stage_m, limit[alive])
        h, d, who = _around_axis(indices, centroid[alive], a[alive], lo, hi,
                                 radius[alive] + core_m + shell_m)  # fmt: skip
        core = d <= radius[alive][who] + core_m
        n_in = alive.size
        reach, n_core = _follow(h[core], who[core], lo, gap_m, n_in)
        shell = ~core & (h <= reach[who])
        n_shell = np.bincount(who[shell], minlength=n_in)
        went = n_core > 0
        ok = went & (n_shell <= max_shell_share * n_core)
        end[alive[went]] = reach[went]
        followed[alive[went]] = True
        free[alive[went & ~ok]] = False
        # On to the next stage: free columns that reached the stage's top (within gap_m).
        on = ok & (reach >= hi - gap_m) & (hi < limit[alive])
        alive = alive[on]
    return end, free & followed


def _around_axis(
    indices: list[_SightIndex],
    centroid: np.ndarray,
    a: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    outer: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The points of every station within ``outer`` (horizontally) of each axis (through
    ``centroid``, ``a`` per unit of height) between heights ``lo`` and ``hi``: their
    heights, their distances from the axis and the axis of each. The candidates (the
    points of the direction cells around each column) are gathered in batches of columns
    of at most ``_SIGHT_POINTS`` (about 100 bytes each), as :func:`line_of_sight` does."""
    hs, ds, whos = [], [], []
    p_lo = centroid + (lo - centroid[:, 2])[:, None] * a
    p_hi = centroid + (hi - centroid[:, 2])[:, None] * a
    for index in indices:
        r0, r1 = p_lo - index.origin, p_hi - index.origin
        horiz = np.hypot(r0[:, 0], r0[:, 1])
        drift = np.hypot(*(r1 - r0)[:, :2].T)
        wide = outer + drift
        az, _ = _directions(r0)
        az_half = np.where(horiz > wide, np.arcsin(np.minimum(wide / np.maximum(horiz, 1e-9), 1.0)),
                           np.pi)  # fmt: skip
        # The elevations of the box's corners: nearest and farthest, lowest and highest.
        near, far = np.maximum(horiz - wide, 1e-6), horiz + wide
        els = np.arctan2(np.stack([r0[:, 2], r0[:, 2], r1[:, 2], r1[:, 2]]),
                         np.stack([near, far, near, far]))  # fmt: skip
        el_lo, el_hi = els.min(axis=0), els.max(axis=0)
        el_lo[horiz <= wide] = np.minimum(el_lo, np.arctan2(r0[:, 2], 1e-6))[horiz <= wide]
        el_hi[horiz <= wide] = np.pi / 2
        el_mid, el_half = 0.5 * (el_lo + el_hi), 0.5 * (el_hi - el_lo)
        q, _, length = index.runs(az, el_mid, az_half, el_half)
        size = np.bincount(q, weights=length, minlength=az.size).astype(np.int64)
        # Columns in batches of at most _SIGHT_POINTS candidates (one column at least).
        for group in _batches(np.arange(az.size), size, _SIGHT_POINTS):
            q, first, length = index.runs(az[group], el_mid[group], az_half[group], el_half[group])
            if q.size == 0:
                continue
            who, point = group[np.repeat(q, length)], index.points_of(first, length)
            pts = index.xyz[point]
            del point
            h = pts[:, 2]
            d = _off_axis(pts, centroid[who], a[who])
            keep = (h > lo[who]) & (h <= hi[who]) & (d <= outer[who])
            hs.append(h[keep])
            ds.append(d[keep])
            whos.append(who[keep])
    if not hs:
        return np.empty(0), np.empty(0), np.empty(0, dtype=np.int64)
    return np.concatenate(hs), np.concatenate(ds), np.concatenate(whos)


def _off_axis(points: np.ndarray, centroid: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Horizontal distance of each point from its axis (through ``centroid``, ``a`` per
    unit of height; one row of each per point) at the point's own height."""
    rel = points - (centroid + (points[:, 2] - centroid[:, 2])[:, None] * a)
    return np.hypot(rel[:, 0], rel[:, 1])


def _follow(
    h: np.ndarray, who: np.ndarray, lo: np.ndarray, gap_m: float, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per column: the highest of its points ``h`` (of column ``who``) reached from ``lo``
    up through points each within ``gap_m`` above the last, and how many were passed."""
    order = np.lexsort((h, who))
    h, who = h[order], who[order]
    steps = np.empty_like(h)
    steps[1:] = h[1:] - h[:-1]
    first = np.ones(h.size, dtype=bool)
    first[1:] = who[1:] != who[:-1]
    steps[first] = h[first] - lo[who[first]]
    start = np.searchsorted(who, np.arange(k))
    pos = np.arange(h.size) - start[who]
    n = np.bincount(who, minlength=k)
    cut = np.full(k, np.iinfo(np.int64).max)
    gap = steps > gap_m
    np.minimum.at(cut, who[gap], pos[gap])
    n = np.minimum(n, cut)
    reach = lo.astype(np.float64).copy()
    has = n > 0
    reach[has] = h[start[has] + n[has] - 1]
    return reach, n


class _LazySight:
    """The cloud's line-of-sight indices, built on first use (by either line-of-sight test)
    and kept for the other: one from ``origin``, or one per station of ``stations`` over
    its own points from its own origin.

    Memory: about 4 bytes per point of the cloud for all the indices together (each holds
    its station's points), plus 8 MB of cell starts per station; while one is built, about
    9 bytes per point of its station, and with stations 1 byte per point of the cloud (its
    finite rows, when the caller did not give them)."""

    def __init__(
        self, xyz: np.ndarray, origin: Any, finite: np.ndarray | None, stations: Stations | None
    ) -> None:
        self._xyz, self._origin, self._finite, self._stations = xyz, origin, finite, stations
        self._indices: list[_SightIndex] | None = None

    @property
    def indices(self) -> list[_SightIndex]:
        if self._indices is None:
            built: list[_SightIndex] = []
            if self._stations is None:
                trim()  # the clustering's freed temporaries, before 9 bytes per point more
                built.append(_SightIndex.build(self._xyz, self._origin, self._finite))
            else:
                # Every station's build reads the whole cloud twice: the finite rows are
                # found once (1 byte per point while the indices are built).
                finite = finite_rows(self._xyz) if self._finite is None else self._finite
                for s, origin in enumerate(self._stations.origins):
                    trim()  # freed temporaries, before 9 bytes per point of the station
                    station = (self._stations.index, s)
                    built.append(_SightIndex.build(self._xyz, origin, finite, station))
            self._indices = built
        return self._indices
