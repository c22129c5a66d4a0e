"""3D refinement of the reprojected stem labels: stem instances that look like stems.

The network labels face pixels; after reprojection the stem-labelled points are cut into
horizontal bands of ``band_m`` of height above ground, grouped into pieces within each
band (voxel linking, :func:`cubeseg.evaluation.clustering.cluster_points`), and each piece is checked
in 3D (cutting first means that a stem the network merged with a crown still gives
stem-shaped pieces below the crown). A piece passes as part of a stem when

* it spans at least ``min_height_m`` vertically (a stem is seen over some height; flat
  patches on the ground or a log are not stems);
* its principal axis (largest eigenvector of the points' covariance) is within
  ``max_tilt_deg`` of vertical (stems stand; crowns' lower edges, ground and logs lie);
* it is elongated along that axis: the square root of the ratio of the two largest
  eigenvalues is at least ``min_elongation`` (a stem seen over 3 m with a 0.3 m
  diameter gives about 10, with a 0.6 m diameter about 4; a crown blob or a shrub
  about 1-2);
* its lowest point is at most ``max_base_height_m`` above the ground, when the ground
  rule gives heights (stems reach down to the ground, although shrubs may hide the
  lowest metre or two; a crown does not).

The pieces of one stem (cut by the bands, or by occlusion: a crown, a shrub, a nearer
stem) are joined: two pieces that pass the shape tests are one stem when each one's
centroid lies within ``join_distance_m`` (horizontally) of the other's axis, extended
to its height. A joined stem is kept when any of its pieces reaches down to the ground,
so an upper piece seen through a gap in the crowns stays with its stem.

Points of rejected instances lose their stem label; kept instances are numbered
``1..K`` in ``stem_instance`` (uint32, 0 = not stem). ``stem_prob`` is never changed.
The tests and their thresholds are described, with the measurements that chose them, in
``docs/refinement.md``.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from cubeseg import kernels
from cubeseg.errors import ConfigError
from cubeseg.evaluation.clustering import cluster_points
from cubeseg.memory import trim
from cubeseg.pointcloud.arrays import finite_rows, grouped, in_threads, positions

__all__ = ["COMPLETE_DEFAULTS", "REFINE_DEFAULTS", "complete_stems", "instance_features",
           "line_of_sight", "occluded_below", "open_above", "refine_stems"]  # fmt: skip

log = logging.getLogger(__name__)

#: Points per block where a whole-scan pass needs temporaries (bounds their memory).
_BLOCK = 1 << 20
#: Candidate points (estimated) per batch of samples of the line-of-sight test (bounds its
#: memory: about 100 bytes each).
_SIGHT_POINTS = 1 << 21
#: Size (radians of azimuth and of elevation) of the direction cells of the line-of-sight
#: index: about a quarter of a degree.
_SIGHT_CELL = 2 * np.pi / 1440

#: Settings of the refinement (config ``refinement``) and their defaults.
REFINE_DEFAULTS: dict[str, Any] = {
    "cluster_distance_m": 0.3,
    "min_points": 10,
    "min_height_m": 1.0,
    "max_tilt_deg": 30.0,
    "min_elongation": 2.0,
    "max_base_height_m": 4.0,
    "join_distance_m": 0.5,
    "band_m": 3.0,
    "occluded_base": True,
    "occluded_share": 0.7,
    "open_top_share": 0.5,
}

#: Settings of the stem completion (config ``refinement``: ``complete``,
#: ``radius_tolerance_m``, ``extend_m``).
COMPLETE_DEFAULTS: dict[str, Any] = {
    "radius_tolerance_m": 0.15,
    "extend_m": 6.0,
    "foot_min_height_m": 0.0,
}


def instance_features(
    xyz: np.ndarray,
    inst: np.ndarray,
    height_m: np.ndarray | None = None,
    *,
    rows: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Per-instance shape figures of points ``xyz`` grouped by ``inst`` (0..K-1, -1 none).

    ``rows``: the point of ``inst[i]`` (and ``height_m[i]``) is ``xyz[rows[i]]`` (no copy of
    those rows is made); ``None``: ``xyz[i]``.

    Returns ``centroid`` ``(K, 3)``, ``axis`` ``(K, 3)`` (unit principal axis, pointing
    up), and ``n``, ``z_extent``, ``tilt_deg`` (principal axis from vertical),
    ``elongation`` (sqrt of the two largest eigenvalues' ratio), ``z_min``, ``z_max``,
    ``base_height_m``
    (lowest height above ground, NaN without heights), ``range_m`` (horizontal distance
    of the centroid to the origin), each ``(K,)``.

    The sums run over the points in blocks, each added in point order (``np.add.at``): the
    same figures, bit for bit, as whole-array ``np.bincount`` sums, in memory of one block.
    """
    inst = np.asarray(inst)
    k = int(inst.max()) + 1 if inst.size and inst.max() >= 0 else 0
    xyz = np.asarray(xyz, dtype=np.float64)

    def blocks() -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """(instance ids, points) of the instance points, a block at a time."""
        for s in range(0, inst.size, _BLOCK):
            ids = inst[s : s + _BLOCK]
            keep = np.flatnonzero(ids >= 0)
            where = keep + s if rows is None else rows[s : s + _BLOCK][keep]
            yield ids[keep].astype(np.int64), xyz[where]

    n = np.zeros(k)
    sums = np.zeros((3, k))
    zmin = np.full(k, np.inf)
    zmax = np.full(k, -np.inf)
    for idx, p in blocks():
        np.add.at(n, idx, 1.0)
        for j in range(3):
            np.add.at(sums[j], idx, p[:, j])
        np.minimum.at(zmin, idx, p[:, 2])
        np.maximum.at(zmax, idx, p[:, 2])
    safe = np.maximum(n, 1)
    mean = np.stack([sums[j] / safe for j in range(3)], 1)
    prod = np.zeros((3, 3, k))
    for idx, p in blocks():
        q = p - mean[idx]
        for a in range(3):
            for b in range(a, 3):
                np.add.at(prod[a, b], idx, q[:, a] * q[:, b])
    cov = np.empty((k, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            cov[:, a, b] = cov[:, b, a] = prod[a, b] / safe
    w, v = np.linalg.eigh(cov)  # ascending eigenvalues
    axis = v[:, :, 2]
    tilt = np.degrees(np.arccos(np.clip(np.abs(axis[:, 2]), 0.0, 1.0)))
    elong = np.sqrt(np.maximum(w[:, 2], 0) / np.maximum(w[:, 1], 1e-12))
    base = np.full(k, np.nan)
    if height_m is not None:
        hb = np.full(k, np.inf)
        for s in range(0, inst.size, _BLOCK):
            ids = inst[s : s + _BLOCK]
            h = np.asarray(height_m[s : s + _BLOCK], dtype=np.float64)
            ok = (ids >= 0) & np.isfinite(h)
            np.minimum.at(hb, ids[ok].astype(np.int64), h[ok])
        base = np.where(np.isfinite(hb), hb, np.nan)
    axis = axis * np.where(axis[:, 2:3] < 0, -1.0, 1.0)  # pointing up
    return {
        "centroid": mean,
        "axis": axis,
        "n": n.astype(np.int64),
        "z_extent": zmax - zmin,
        "z_min": zmin,
        "z_max": zmax,
        "tilt_deg": tilt,
        "elongation": elong,
        "base_height_m": base,
        "range_m": np.hypot(mean[:, 0], mean[:, 1]),
    }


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
    def build(cls, xyz: np.ndarray, origin: Any, finite: np.ndarray | None = None) -> _SightIndex:
        """The index of ``xyz``'s points with finite coordinates (``finite``, when known:
        :func:`cubeseg.pointcloud.arrays.finite_rows` of ``xyz``)."""
        o = np.asarray(origin, dtype=np.float64)
        n = xyz.shape[0]
        n_az = int(round(2 * np.pi / _SIGHT_CELL))
        n_el = n_az // 2 + 1
        cell = 2 * np.pi / n_az
        top = -np.inf

        def blocks() -> Iterator[tuple[np.ndarray, np.ndarray]]:
            nonlocal top  # the highest elevation, on the way
            for idx, key, el in cls._cells(xyz, o, cell, n_az, n_el, finite):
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
        cell: float,
        n_az: int,
        n_el: int,
        finite: np.ndarray | None,
    ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per block of the scan: its points with finite coordinates (indices), their
        direction cells and their elevations; blocks computed on the kernels' threads."""

        def one(s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            ok = finite_rows(xyz[s : s + _BLOCK]) if finite is None else finite[s : s + _BLOCK]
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
) -> tuple[np.ndarray, np.ndarray]:
    """What the scanner saw along its line of sight to each sample point.

    Scan points within ``half_width_m`` of the line (at the sample's range) are looked
    at: those whose direction from the scanner lies within ``theta = half_width_m / range``
    of the sample's (chord of the unit directions at most ``2 sin(theta / 2)``). Returns two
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
    theta = half_width_m / np.maximum(rng, 1e-6)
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


def occluded_below(
    xyz: np.ndarray | _SightIndex,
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
    """
    k = centroid.shape[0]
    share = np.full(k, np.nan)
    top = z_min - step_m
    bottom = z_min - base_height_m + min_height_m
    ok = np.isfinite(top) & np.isfinite(bottom) & (top >= bottom)
    if not ok.any():
        return share
    idx = np.flatnonzero(ok)
    samples, who = _axis_samples(centroid[idx], axis[idx], top[idx], bottom[idx], step_m)
    hidden, _ = line_of_sight(xyz, samples, origin=origin)
    n_s = np.bincount(who, minlength=idx.size)
    n_h = np.bincount(who, weights=hidden, minlength=idx.size)
    share[idx] = n_h / np.maximum(n_s, 1)
    return share


def open_above(
    xyz: np.ndarray | _SightIndex,
    centroid: np.ndarray,
    axis: np.ndarray,
    z_max: np.ndarray,
    *,
    origin: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
    step_m: float = 0.5,
    reach_m: float = 2.0,
    half_width_m: float = 0.15,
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
    is kept: too little of it can be judged).
    """
    index = xyz if isinstance(xyz, _SightIndex) else _SightIndex.build(xyz, origin)
    samples, who = _axis_samples(centroid, axis, z_max + step_m, z_max + reach_m, step_m)
    hidden, surface = line_of_sight(index, samples, half_width_m=half_width_m)
    # Above the scan's highest return no ray was sent (the scanner's field of view ends):
    # there nothing was seen through, nothing is known.
    s = samples - index.origin
    known = np.arctan2(s[:, 2], np.hypot(s[:, 0], s[:, 1])) < index.top_elevation - np.radians(1.0)
    k = centroid.shape[0]
    n_s = np.bincount(who, weights=known, minlength=k)
    n_t = np.bincount(who, weights=known & ~hidden & ~surface, minlength=k)
    share = np.full(k, np.nan)
    # Judge only where at least half of the samples, and two, lie within the field of view.
    n_all = np.bincount(who, minlength=k)
    has = (n_s >= 2) & (2 * n_s >= n_all)
    share[has] = n_t[has] / n_s[has]
    return share


def _join_pieces(
    feats: dict[str, np.ndarray], shaped: np.ndarray, join_m: float
) -> tuple[np.ndarray, int]:
    """Group label of every instance: stem-shaped pieces on one axis share a group."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    k = shaped.size
    idx = np.flatnonzero(shaped)
    c = feats["centroid"][idx]
    a = feats["axis"][idx]
    # Horizontal offset of centroid j from axis i, extended to j's height: (m, m).
    dz = c[None, :, 2] - c[:, None, 2]
    along = dz / np.maximum(a[:, None, 2], 1e-6)
    px = c[:, None, 0] + a[:, None, 0] * along
    py = c[:, None, 1] + a[:, None, 1] * along
    off = np.hypot(c[None, :, 0] - px, c[None, :, 1] - py)
    link = (off <= join_m) & (off.T <= join_m)
    np.fill_diagonal(link, False)
    ii, jj = np.nonzero(link)
    n_comp, comp = connected_components(
        coo_matrix((np.ones(ii.size), (ii, jj)), shape=(idx.size, idx.size)), directed=False
    )
    group = np.arange(k)
    # Each component takes the index of its first member as its group label.
    first = np.full(n_comp, k)
    np.minimum.at(first, comp, idx)
    group[idx] = first[comp]
    return group, int(idx.size - n_comp)


def refine_stems(
    xyz: np.ndarray,
    stem_label: np.ndarray,
    *,
    height_m: np.ndarray | None = None,
    cluster_distance_m: float = REFINE_DEFAULTS["cluster_distance_m"],
    min_points: int = REFINE_DEFAULTS["min_points"],
    min_height_m: float = REFINE_DEFAULTS["min_height_m"],
    max_tilt_deg: float = REFINE_DEFAULTS["max_tilt_deg"],
    min_elongation: float = REFINE_DEFAULTS["min_elongation"],
    max_base_height_m: float | None = REFINE_DEFAULTS["max_base_height_m"],
    join_distance_m: float | None = REFINE_DEFAULTS["join_distance_m"],
    band_m: float | None = REFINE_DEFAULTS["band_m"],
    occluded_base: bool = REFINE_DEFAULTS["occluded_base"],
    occluded_share: float = REFINE_DEFAULTS["occluded_share"],
    open_top_share: float | None = REFINE_DEFAULTS["open_top_share"],
    origin: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
    finite: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Refined labels and stem instances of a labelled scan.

    Parameters
    ----------
    xyz
        ``(N, 3)`` coordinates (m, z up); NaN rows (invalid points) are never stem.
    stem_label
        ``(N,)`` 0/1 labels after reprojection (and the ground rule).
    height_m
        ``(N,)`` height above ground (``results/ground``), or ``None``: then the base
        test is skipped.
    cluster_distance_m, min_points, min_height_m, max_tilt_deg, min_elongation,
    max_base_height_m, join_distance_m, band_m
        See the module docstring (config ``refinement``); ``max_base_height_m: None``
        skips the base test, ``join_distance_m: None`` the joining, ``band_m: None`` the
        cutting into bands (whole clusters are tested).
    occluded_base, occluded_share
        With ``occluded_base``, a stem whose lowest piece is higher than
        ``max_base_height_m`` is kept when at least ``occluded_share`` of the line of
        sight to its axis below that piece is hidden by nearer points
        (:func:`occluded_below`): its foot was behind something, not missing.
    open_top_share
        A stem is rejected when at least this share of its axis in the 2 m above its
        highest piece was seen through (:func:`open_above`): it ends in free space, as a
        pole or a post does, while a tree's stem goes on into its upper stem and crown.
        ``None`` skips the test.
    origin
        Scanner position in the coordinates of ``xyz`` (for the occlusion test).
    finite
        ``(N,)`` bool, the rows of ``xyz`` with finite coordinates when the caller has them
        (:func:`cubeseg.pointcloud.arrays.finite_rows`), or ``None``: computed here.

    Notes
    -----
    Memory: about 60 bytes per stem point for the clustering and 100 for the figures,
    plus ``K^2`` floats for the joining of ``K`` stem-shaped pieces.

    Returns
    -------
    (stem_label, stem_instance, counts)
        ``(N,)`` uint8 refined labels, ``(N,)`` uint32 instance ids (0 = not stem), and
        ``instances``, ``kept``, ``rejected_*`` counts per failed test, ``points_removed``.
    """
    _check_settings(cluster_distance_m, min_points, min_height_m, max_tilt_deg,
                    min_elongation, occluded_share, open_top_share, band_m)  # fmt: skip
    n = stem_label.shape[0]
    label = np.asarray(stem_label, dtype=np.uint8).copy()
    label[~(finite_rows(xyz) if finite is None else finite)] = 0
    sel = positions(label != 0)
    counts = {"instances": 0, "kept": 0, "joined": 0, "rejected_small": 0, "rejected_height": 0,
              "rejected_tilt": 0, "rejected_elongation": 0, "rejected_base": 0,
              "kept_occluded": 0, "rejected_open_top": 0, "points_removed": 0}  # fmt: skip
    if sel.size == 0:
        return label, np.zeros(n, dtype=np.uint32), counts
    hs = None if height_m is None else height_m[sel]
    pts = _banded(xyz, sel, hs, band_m, cluster_distance_m)
    inst = cluster_points(pts, cluster_distance_m, int(min_points))
    del pts  # 24 bytes per stem point, not needed by the tests below
    feats = instance_features(xyz, inst, hs, rows=sel)
    k = feats["n"].size
    too_low, tilted, flat, high = _shape_tests(
        feats, min_height_m, max_tilt_deg, min_elongation,
        max_base_height_m if height_m is not None else None,
    )  # fmt: skip
    shaped = ~(too_low | tilted | flat)
    group = np.arange(k)
    n_joined = 0
    if join_distance_m is not None and shaped.sum() > 1:
        group, n_joined = _join_pieces(feats, shaped, float(join_distance_m))
    # A group of pieces is a stem when one of its pieces reaches the ground.
    grounded = np.zeros(k, dtype=bool)
    np.logical_or.at(grounded, group[shaped & ~high], True)
    sight = _LazySight(xyz, origin, finite)  # built once, for both line-of-sight tests
    n_occluded = 0
    if occluded_base and high.any() and height_m is not None:
        hidden = _hidden_feet(sight, feats, group, shaped & ~grounded[group], occluded_share)
        grounded[group[hidden]] = True
        n_occluded = int(hidden.size)
    ok = shaped & grounded[group]
    n_open = 0
    if open_top_share is not None and ok.any():
        ended = _open_tops(sight, feats, group, ok, open_top_share)
        n_open = int(ended.size)
        ok &= ~np.isin(group, ended)
    kept_groups = np.unique(group[ok])
    ids = _instance_ids(inst, group, ok, kept_groups)
    instance = np.zeros(n, dtype=np.uint32)  # made here: not held during the clustering
    instance[sel] = ids
    removed = sel[ids == 0]
    label[removed] = 0
    counts.update(
        instances=int(k),
        kept=int(kept_groups.size),
        joined=int(n_joined),
        rejected_small=int(np.count_nonzero(inst < 0)),
        rejected_height=int(too_low.sum()),
        rejected_tilt=int((tilted & ~too_low).sum()),
        rejected_elongation=int((flat & ~too_low & ~tilted).sum()),
        rejected_base=int((shaped & ~ok).sum()),
        kept_occluded=n_occluded,
        rejected_open_top=n_open,
        points_removed=int(removed.size),
    )
    log.info(
        "refinement: %d instances, %d kept as stems; rejected %d low, %d tilted, %d not "
        "elongated, %d off the ground; %d points unlabelled (%d in clusters under %d points)",
        k, counts["kept"], counts["rejected_height"], counts["rejected_tilt"],
        counts["rejected_elongation"], counts["rejected_base"], counts["points_removed"],
        counts["rejected_small"], int(min_points),
    )  # fmt: skip
    return label, instance, counts


def _shape_tests(
    feats: dict[str, np.ndarray],
    min_height_m: float,
    max_tilt_deg: float,
    min_elongation: float,
    max_base_height_m: float | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per piece: too low, tilted, not elongated, and based too high above the ground.

    A bound at its loosest value (0 m, 90 deg, 1, ``None``) switches its test off; an
    unknown base height (NaN) passes."""
    k = feats["n"].size
    too_low = feats["z_extent"] < min_height_m
    tilted = feats["tilt_deg"] > max_tilt_deg if max_tilt_deg < 90 else np.zeros(k, bool)
    flat = feats["elongation"] < min_elongation if min_elongation > 1 else np.zeros(k, bool)
    high = np.zeros(k, dtype=bool)
    if max_base_height_m is not None:
        with np.errstate(invalid="ignore"):
            high = feats["base_height_m"] > max_base_height_m
    return too_low, tilted, flat, high


def _instance_ids(
    inst: np.ndarray, group: np.ndarray, ok: np.ndarray, kept_groups: np.ndarray
) -> np.ndarray:
    """Instance id (1.., 0 = none) of each stem point from its piece (``inst``, -1 = a
    speck): the kept pieces' groups numbered in order."""
    gid = np.zeros(group.size, dtype=np.uint32)
    gid[kept_groups] = np.arange(1, kept_groups.size + 1, dtype=np.uint32)
    new_id = np.zeros(group.size, dtype=np.uint32)
    new_id[ok] = gid[group[ok]]
    return np.where(inst >= 0, new_id[np.maximum(inst, 0)], 0).astype(np.uint32)


def _check_settings(
    cluster_distance_m: float,
    min_points: int,
    min_height_m: float,
    max_tilt_deg: float,
    min_elongation: float,
    occluded_share: float,
    open_top_share: float | None,
    band_m: float | None,
) -> None:
    """Raise :class:`ConfigError` for a refinement setting out of its range."""
    if not cluster_distance_m > 0:
        raise ConfigError(f"refinement.cluster_distance_m={cluster_distance_m!r}: expected > 0")
    if int(min_points) < 1:
        raise ConfigError(f"refinement.min_points={min_points!r}: expected >= 1")
    if not 0 < max_tilt_deg <= 90:
        raise ConfigError(f"refinement.max_tilt_deg={max_tilt_deg!r}: expected 0 < tilt <= 90")
    if not min_elongation >= 1:
        raise ConfigError(f"refinement.min_elongation={min_elongation!r}: expected >= 1")
    if not min_height_m >= 0:
        raise ConfigError(f"refinement.min_height_m={min_height_m!r}: expected >= 0")
    if not 0 <= occluded_share <= 1:
        raise ConfigError(f"refinement.occluded_share={occluded_share!r}: expected 0..1")
    if open_top_share is not None and not 0 < open_top_share <= 1:
        raise ConfigError(
            f"refinement.open_top_share={open_top_share!r}: expected 0 < share <= 1, or null"
        )
    if band_m is not None and not band_m > 0:
        raise ConfigError(f"refinement.band_m={band_m!r}: expected > 0, or null")


def _banded(
    xyz: np.ndarray,
    sel: np.ndarray,
    height_m: np.ndarray | None,
    band_m: float | None,
    cluster_distance_m: float,
) -> np.ndarray:
    """The stem points ``xyz[sel]`` (a copy), each horizontal band of ``band_m`` lifted apart
    from the next.

    Bands are of height above ground where known (else above the lowest stem point): a
    stem merged with a crown then gives stem-shaped pieces below and blobs above, tested
    one by one and joined again along their axis. ``band_m: None`` leaves the points as they
    are. The bands are computed in blocks (temporaries of one block)."""
    out = xyz[sel]
    if band_m is None:
        return out
    z0 = np.nanmin(out[:, 2])
    lift = 10.0 * band_m + 10.0 * cluster_distance_m  # bands never touch
    for s in range(0, sel.size, _BLOCK):
        z = out[s : s + _BLOCK, 2]
        base = z - z0
        if height_m is not None:
            hs = np.asarray(height_m[s : s + _BLOCK], dtype=np.float64)
            base = np.where(np.isfinite(hs), hs, base)
        z += np.floor(np.maximum(base, 0.0) / band_m) * lift
    return out


class _LazySight:
    """The scan's :class:`_SightIndex`, built on first use (by either line-of-sight test)."""

    def __init__(self, xyz: np.ndarray, origin: Any, finite: np.ndarray | None) -> None:
        self._xyz, self._origin, self._finite = xyz, origin, finite
        self._index: _SightIndex | None = None

    @property
    def index(self) -> _SightIndex:
        if self._index is None:
            trim()  # the clustering's freed temporaries, before 9 bytes per point more
            self._index = _SightIndex.build(self._xyz, self._origin, self._finite)
        return self._index


def _extreme_piece(
    pieces: np.ndarray, group: np.ndarray, value: np.ndarray, *, lowest: bool
) -> np.ndarray:
    """Per group among ``pieces``: the piece of the lowest (or highest) ``value``, the first
    one on ties, in the order the groups are first met."""
    best: dict[int, int] = {}
    for i in pieces:
        g = int(group[i])
        if g not in best or (value[i] < value[best[g]] if lowest else value[i] > value[best[g]]):
            best[g] = int(i)
    return np.fromiter(best.values(), dtype=np.int64, count=len(best))


def _hidden_feet(
    sight: _LazySight,
    feats: dict[str, np.ndarray],
    group: np.ndarray,
    lost: np.ndarray,
    occluded_share: float,
) -> np.ndarray:
    """The lowest pieces of the ungrounded stems (``lost``, a mask of pieces) whose line
    of sight below is hidden by nearer points (:func:`occluded_below`)."""
    piece = _extreme_piece(np.flatnonzero(lost), group, feats["z_min"], lowest=True)
    if piece.size == 0:
        return piece
    share = occluded_below(
        sight.index,
        feats["centroid"][piece],
        feats["axis"][piece],
        feats["z_min"][piece],
        feats["base_height_m"][piece],
        origin=sight.index.origin,
    )
    return piece[np.nan_to_num(share, nan=0.0) >= occluded_share]


def _open_tops(
    sight: _LazySight,
    feats: dict[str, np.ndarray],
    group: np.ndarray,
    ok: np.ndarray,
    open_top_share: float,
) -> np.ndarray:
    """The groups among the kept stems (``ok``, a mask of pieces) that end in free space
    (poles, posts): the top of each one's highest piece was seen through
    (:func:`open_above`)."""
    piece = _extreme_piece(np.flatnonzero(ok), group, feats["z_max"], lowest=False)
    share = open_above(
        sight.index, feats["centroid"][piece], feats["axis"][piece], feats["z_max"][piece]
    )
    return group[piece[share >= open_top_share]]


def complete_stems(
    xyz: np.ndarray,
    stem_label: np.ndarray,
    stem_instance: np.ndarray,
    *,
    ground: np.ndarray | None = None,
    height_m: np.ndarray | None = None,
    band_m: float | None = REFINE_DEFAULTS["band_m"],
    radius_tolerance_m: float = COMPLETE_DEFAULTS["radius_tolerance_m"],
    extend_m: float = COMPLETE_DEFAULTS["extend_m"],
    foot_min_height_m: float | None = COMPLETE_DEFAULTS["foot_min_height_m"],
    in_place: bool = False,
    finite: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Label the points of each kept stem that the network missed.

    Every piece of a kept stem (its points in one band of ``band_m`` of height above
    ground) gives a cylinder: its principal axis through its centroid, a radius equal to
    the median distance of its points from that axis plus ``radius_tolerance_m``, from
    ``extend_m`` below its lowest to ``extend_m`` above its highest point. Valid points
    that are not stem and fall inside become stem points of that stem, unless they are
    ground points lower than ``foot_min_height_m`` above the ground (``None``: no ground
    point joins; without heights no ground point joins either).
    Returns the new labels, the new instance ids and the number of points added; with
    ``in_place`` those are ``stem_label`` and ``stem_instance`` themselves (uint8 and uint32
    arrays), written in place instead of copied (5 bytes per point less). ``finite``: the
    rows of ``xyz`` with finite coordinates when the caller has them, as in
    :func:`refine_stems`.
    """
    if not radius_tolerance_m >= 0 or not extend_m >= 0:
        raise ConfigError(
            f"refinement.radius_tolerance_m={radius_tolerance_m!r} and "
            f"refinement.extend_m={extend_m!r}: expected numbers >= 0"
        )
    if in_place:
        if stem_label.dtype != np.uint8 or stem_instance.dtype != np.uint32:
            raise ValueError("in_place needs stem_label uint8 and stem_instance uint32")
        label, inst = stem_label, stem_instance
    else:
        label = np.asarray(stem_label, dtype=np.uint8).copy()
        inst = np.asarray(stem_instance, dtype=np.uint32).copy()
    sel = np.flatnonzero(inst > 0)
    if sel.size == 0:
        return label, inst, 0
    free = (label == 0) & (finite_rows(xyz) if finite is None else finite)
    if ground is not None:
        is_ground = np.asarray(ground, dtype=bool)
        if foot_min_height_m is None or height_m is None:
            free &= ~is_ground
        else:
            # The ground filter's threshold (0.3 m for CSF) takes the foot of every stem:
            # inside a kept stem's cylinder, ground points above the cloth join the stem
            # (compared in float64, in blocks: no float64 copy of the heights).
            hag = np.asarray(height_m)
            foot = float(foot_min_height_m)
            with np.errstate(invalid="ignore"):
                for s in range(0, free.size, _BLOCK):
                    h = hag[s : s + _BLOCK].astype(np.float64)
                    free[s : s + _BLOCK] &= ~is_ground[s : s + _BLOCK] | (h >= foot)
    cand = positions(free)
    del free
    if cand.size == 0:
        return label, inst, 0
    key = inst[sel].astype(np.int64)
    if band_m is not None:
        base = xyz[sel, 2] - np.nanmin(xyz[sel, 2])
        if height_m is not None:
            hs = np.asarray(height_m, dtype=np.float64)[sel]
            base = np.where(np.isfinite(hs), hs, base)
        key = key * 100_000 + np.floor(np.maximum(base, 0.0) / band_m).astype(np.int64)
    _, piece = np.unique(key, return_inverse=True)
    feats = instance_features(xyz, piece, rows=sel)
    order = np.argsort(piece, kind="stable")
    bounds = np.searchsorted(piece[order], np.arange(feats["n"].size + 1))
    cyl = []  # per piece: its members, axis point and direction, radius, z range, reach
    for p in range(feats["n"].size):
        members = sel[order[bounds[p] : bounds[p + 1]]]
        pts = xyz[members]
        c, a = feats["centroid"][p], feats["axis"][p]
        q = pts - c
        radius = float(np.median(np.linalg.norm(q - np.outer(q @ a, a), axis=1)))
        zlo, zhi = pts[:, 2].min() - extend_m, pts[:, 2].max() + extend_m
        # A leaning axis moves across the height range: widen the search accordingly.
        reach = (
            radius
            + radius_tolerance_m
            + np.hypot(a[0], a[1]) / max(a[2], 1e-6) * max(c[2] - zlo, zhi - c[2])
        )
        cyl.append((members, c, a, radius, zlo, zhi, reach))
    grid = _DiskGrid(xyz, cand, np.array([c[1][:2] for c in cyl]), np.array([c[6] for c in cyl]))
    added = 0
    for p, (members, c, a, radius, zlo, zhi, _reach) in enumerate(cyl):
        idx = grid.within(p)
        if idx.size == 0:
            continue
        idx = idx[(xyz[idx, 2] >= zlo) & (xyz[idx, 2] <= zhi) & (label[idx] == 0)]
        q = xyz[idx] - c
        d = np.linalg.norm(q - np.outer(q @ a, a), axis=1)
        hit = idx[d <= radius + radius_tolerance_m]
        label[hit] = 1
        inst[hit] = inst[members[0]]
        added += int(hit.size)
    log.info("stem completion: %d points added to %d stems", added, int(np.unique(inst[sel]).size))
    return label, inst, added


class _DiskGrid:
    """The candidate points within a horizontal distance of each of K centres, by a grid.

    Only the cells that some disk's bounding box overlaps are indexed: the candidates'
    cells are computed (two floors per point, in each of two passes), those in a needed
    cell are sorted by cell, and each disk reads its cells' runs and keeps the points within its radius
    (``dx*dx + dy*dy <= r*r``, the same set a KD-tree's ball query gives)."""

    _MAX_CELLS = 1 << 22

    def __init__(
        self, xyz: np.ndarray, cand: np.ndarray, centre: np.ndarray, reach: np.ndarray
    ) -> None:
        self.xyz, self.centre, self.reach = xyz, centre.reshape(-1, 2), reach
        if reach.size == 0:
            self.sub = cand[:0]
            return
        lo = (self.centre - reach[:, None]).min(axis=0)
        hi = (self.centre + reach[:, None]).max(axis=0)
        g = max(1.0, float(np.sqrt((hi - lo).prod() / self._MAX_CELLS)))
        ny = int(np.floor((hi[1] - lo[1]) / g)) + 1
        self.lo, self.g, self.ny = lo, g, ny
        nx = int(np.floor((hi[0] - lo[0]) / g)) + 1
        # the cells of each disk's bounding box: (ix0, ix1, iy0, iy1)
        c0 = np.floor((self.centre - reach[:, None] - lo) / g).astype(np.int64)
        c1 = np.floor((self.centre + reach[:, None] - lo) / g).astype(np.int64)
        self.box = np.stack([c0[:, 0], c1[:, 0], c0[:, 1], c1[:, 1]], axis=1)
        need = np.zeros(nx * ny, dtype=bool)
        for ix0, ix1, iy0, iy1 in self.box:
            need.reshape(nx, ny)[ix0 : ix1 + 1, iy0 : iy1 + 1] = True
        # the candidates in a needed cell, sorted by cell (candidate order within a cell);
        # 4 bytes per point kept
        self.sub, self.start = grouped(
            lambda: self._needed(xyz, cand, need, nx, ny), nx * ny, cand.dtype
        )

    def _needed(
        self, xyz: np.ndarray, cand: np.ndarray, need: np.ndarray, nx: int, ny: int
    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Per block of ``cand``: the candidates in a needed cell and their cells (blocks
        computed on the kernels' threads, yielded in order)."""
        lo, g = self.lo, self.g

        def one(s: int) -> tuple[np.ndarray, np.ndarray]:
            c = cand[s : s + _BLOCK]
            ix = np.floor((xyz[c, 0] - lo[0]) / g)
            iy = np.floor((xyz[c, 1] - lo[1]) / g)
            inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
            k = np.where(inside, ix * ny + iy, 0).astype(np.int32)  # at most 4 M cells
            keep = inside & need[k]
            return c[keep], k[keep]

        yield from in_threads(one, range(0, cand.size, _BLOCK), kernels.get_num_threads())

    def within(self, k: int) -> np.ndarray:
        """The candidates within ``reach[k]`` of ``centre[k]`` (indices into ``xyz``)."""
        if self.sub.size == 0:
            return self.sub
        ix0, ix1, iy0, iy1 = self.box[k]
        rows = np.arange(ix0, ix1 + 1) * self.ny
        runs = [self.sub[self.start[r + iy0] : self.start[r + iy1 + 1]] for r in rows]
        idx = np.concatenate(runs)
        dx = self.xyz[idx, 0] - self.centre[k, 0]
        dy = self.xyz[idx, 1] - self.centre[k, 1]
        r = float(self.reach[k])
        return idx[dx * dx + dy * dy <= r * r]
