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

import itertools
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from cubeseg.errors import ConfigError
from cubeseg.evaluation.clustering import cluster_points

__all__ = ["COMPLETE_DEFAULTS", "REFINE_DEFAULTS", "complete_stems", "instance_features",
           "line_of_sight", "occluded_below", "open_above", "refine_stems"]  # fmt: skip

log = logging.getLogger(__name__)

#: Points per block where a whole-scan pass needs temporaries (bounds their memory).
_BLOCK = 1 << 20
#: Azimuth shifts of a line-of-sight window: itself and its copies across +-pi.
_SHIFTS = (0.0, 2 * np.pi, -2 * np.pi)
#: Candidate points per KD-tree of the line-of-sight test (bounds its memory: ~100 B each).
_SIGHT_POINTS = 1 << 21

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
    xyz: np.ndarray, inst: np.ndarray, height_m: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Per-instance shape figures of points ``xyz`` grouped by ``inst`` (0..K-1, -1 none).

    Returns ``centroid`` ``(K, 3)``, ``axis`` ``(K, 3)`` (unit principal axis, pointing
    up), and ``n``, ``z_extent``, ``tilt_deg`` (principal axis from vertical),
    ``elongation`` (sqrt of the two largest eigenvalues' ratio), ``z_min``, ``z_max``,
    ``base_height_m``
    (lowest height above ground, NaN without heights), ``range_m`` (horizontal distance
    of the centroid to the origin), each ``(K,)``.
    """
    keep = inst >= 0
    k = int(inst[keep].max()) + 1 if keep.any() else 0
    idx = inst[keep]
    p = np.asarray(xyz, dtype=np.float64)[keep]
    n = np.bincount(idx, minlength=k).astype(np.float64)
    safe = np.maximum(n, 1)
    mean = np.stack([np.bincount(idx, weights=p[:, j], minlength=k) / safe for j in range(3)], 1)
    q = p - mean[idx]
    cov = np.empty((k, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            c = np.bincount(idx, weights=q[:, a] * q[:, b], minlength=k) / safe
            cov[:, a, b] = cov[:, b, a] = c
    w, v = np.linalg.eigh(cov)  # ascending eigenvalues
    axis = v[:, :, 2]
    tilt = np.degrees(np.arccos(np.clip(np.abs(axis[:, 2]), 0.0, 1.0)))
    elong = np.sqrt(np.maximum(w[:, 2], 0) / np.maximum(w[:, 1], 1e-12))
    zmin = np.full(k, np.inf)
    zmax = np.full(k, -np.inf)
    np.minimum.at(zmin, idx, p[:, 2])
    np.maximum.at(zmax, idx, p[:, 2])
    base = np.full(k, np.nan)
    if height_m is not None:
        h = np.asarray(height_m, dtype=np.float64)[keep]
        hb = np.full(k, np.inf)
        ok = np.isfinite(h)
        np.minimum.at(hb, idx[ok], h[ok])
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
    """A scan's valid points sorted by azimuth from the scanner (built once per scan for the
    line-of-sight tests), and the elevation of its highest return. The points themselves
    are not copied: ``order`` indexes the scan's ``xyz``."""

    origin: np.ndarray
    xyz: np.ndarray  # (N, 3) the scan's points (not a copy)
    order: np.ndarray  # (M,) indices into xyz of its M valid points, by azimuth (stable)
    az_sorted: np.ndarray  # (M,) their azimuths, sorted
    top_elevation: float  # radians; 0 for an empty scan

    @classmethod
    def build(cls, xyz: np.ndarray, origin: Any) -> _SightIndex:
        o = np.asarray(origin, dtype=np.float64)
        finite = np.flatnonzero(np.all(np.isfinite(xyz), axis=1))
        az = np.empty(finite.size)
        top = 0.0 if finite.size == 0 else -np.inf
        for s in range(0, finite.size, _BLOCK):  # azimuths and the highest elevation, in blocks
            rel = cls._relative(xyz, finite[s : s + _BLOCK], o)
            az[s : s + _BLOCK] = np.arctan2(rel[:, 1], rel[:, 0])
            elevation = np.arctan2(rel[:, 2], np.hypot(rel[:, 0], rel[:, 1]))
            top = max(top, float(np.max(elevation)))
        order = np.argsort(az, kind="stable")
        return cls(o, xyz, finite[order], az[order], float(top))

    @staticmethod
    def _relative(xyz: np.ndarray, idx: np.ndarray, origin: np.ndarray) -> np.ndarray:
        rel = xyz[idx]
        if np.any(origin != 0):  # x - 0.0 is x (also -0.0): skip the subtraction then
            rel -= origin
        return rel

    def points(self, positions: np.ndarray) -> np.ndarray:
        """The points at sorted ``positions`` of ``order``, relative to the origin, in scan order."""
        return self._relative(self.xyz, np.sort(self.order[positions]), self.origin)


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
    at. Returns two ``(S,)`` bool arrays: ``hidden`` (a point lies at least ``margin_m``
    nearer than the sample: something in front hides it) and ``surface`` (a point lies
    within ``margin_m`` of the sample's range: there is a surface there). A sample that
    is neither was seen through: the ray passed it (or returned nothing).

    Memory: only the points within the samples' azimuth windows are indexed (KD-trees of
    their directions, one per group of samples in azimuth order, each over at most
    ``_SIGHT_POINTS`` candidates), so the test's memory is bounded whatever the scan's
    size; the azimuth sort of the whole scan (16 bytes per point) is done once when ``xyz``
    is a prebuilt index (then ``origin`` is the index's).
    """
    from scipy.spatial import cKDTree

    index = xyz if isinstance(xyz, _SightIndex) else _SightIndex.build(xyz, origin)
    s = samples - index.origin
    hidden = np.zeros(s.shape[0], dtype=bool)
    surface = np.zeros(s.shape[0], dtype=bool)
    if s.shape[0] == 0:
        return hidden, surface
    rng = np.linalg.norm(s, axis=1)
    theta = half_width_m / np.maximum(rng, 1e-6)
    az_s = np.arctan2(s[:, 1], s[:, 0])
    # A cone of half-angle theta spans theta / cos(elevation) of azimuth (all of it near
    # the zenith): the window of candidate points must be as wide.
    cos_el = np.hypot(s[:, 0], s[:, 1]) / np.maximum(rng, 1e-9)
    window = np.minimum(2.0 * theta / np.maximum(cos_el, 1e-3), np.pi)
    # Each sample's candidates: the points within its azimuth window, found in the sorted
    # azimuths (the window also shifted by +-2 pi, for the ones that wrap around).
    az_sorted = index.az_sorted
    lo = np.stack([np.searchsorted(az_sorted, az_s - window + sh) for sh in _SHIFTS], axis=1)
    hi = np.stack([np.searchsorted(az_sorted, az_s + window + sh) for sh in _SHIFTS], axis=1)
    size = np.maximum(hi - lo, 0).sum(axis=1)
    unit = s / np.maximum(rng, 1e-9)[:, None]
    radius = 2 * np.sin(theta / 2)
    # Samples in azimuth order, in groups whose windows hold at most _SIGHT_POINTS points:
    # one KD-tree of directions per group over the union of its windows. A sample's hits
    # lie within its own window (twice as wide as its cone), so they do not depend on
    # the grouping; memory stays bounded whatever the scan's size.
    for group in _sample_groups(np.argsort(az_s, kind="stable"), size, _SIGHT_POINTS):
        pos = _union_of_ranges(lo[group].ravel(), hi[group].ravel())
        if pos.size == 0:
            continue
        rel = index.points(pos)
        prange = np.linalg.norm(rel, axis=1)
        tree = cKDTree(rel / np.maximum(prange, 1e-9)[:, None])
        del rel
        hits = tree.query_ball_point(unit[group], radius[group])
        del tree
        counts = np.fromiter(map(len, hits), dtype=np.int64, count=len(hits))
        who = np.repeat(np.arange(len(hits)), counts)  # the sample (in group) of each hit
        r = prange[np.fromiter(itertools.chain.from_iterable(hits), np.int64, int(counts.sum()))]
        rg = rng[group][who]
        hidden[group] = np.bincount(who[r < rg - margin_m], minlength=len(hits)) > 0
        surface[group] = np.bincount(who[np.abs(r - rg) <= margin_m], minlength=len(hits)) > 0
    return hidden, surface


def _sample_groups(by_az: np.ndarray, size: np.ndarray, budget: int) -> Iterator[np.ndarray]:
    """Consecutive runs of ``by_az`` whose ``size`` sums to at most ``budget`` (one at least)."""
    total = np.cumsum(size[by_az])
    start = 0
    while start < by_az.size:
        base = int(total[start - 1]) if start else 0
        stop = max(int(np.searchsorted(total, base + budget, side="right")), start + 1)
        yield by_az[start:stop]
        start = stop


def _union_of_ranges(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The sorted positions in the union of the half-open ranges ``[lo, hi)``."""
    keep = hi > lo
    lo, hi = lo[keep], hi[keep]
    if lo.size == 0:
        return np.empty(0, dtype=np.int64)
    o = np.argsort(lo, kind="stable")
    lo, hi = lo[o], np.maximum.accumulate(hi[o])
    first = np.ones(lo.size, dtype=bool)
    first[1:] = lo[1:] > hi[:-1]  # a range that starts after all earlier ones end
    starts = lo[first]
    ends = hi[np.append(np.flatnonzero(first)[1:] - 1, lo.size - 1)]
    return np.concatenate([np.arange(a, b) for a, b in zip(starts, ends, strict=True)])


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
    label[~np.all(np.isfinite(xyz), axis=1)] = 0
    sel = np.flatnonzero(label)
    instance = np.zeros(n, dtype=np.uint32)
    counts = {"instances": 0, "kept": 0, "joined": 0, "rejected_small": 0, "rejected_height": 0,
              "rejected_tilt": 0, "rejected_elongation": 0, "rejected_base": 0,
              "kept_occluded": 0, "rejected_open_top": 0, "points_removed": 0}  # fmt: skip
    if sel.size == 0:
        return label, instance, counts
    hs = None if height_m is None else height_m[sel]
    pts = _banded(xyz[sel], hs, band_m, cluster_distance_m)
    inst = cluster_points(pts, cluster_distance_m, int(min_points))
    feats = instance_features(xyz[sel], inst, hs)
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
    sight = _LazySight(xyz, origin)  # built once, for both line-of-sight tests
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
    pts: np.ndarray, height_m: np.ndarray | None, band_m: float | None, cluster_distance_m: float
) -> np.ndarray:
    """The stem points, each horizontal band of ``band_m`` lifted apart from the next.

    Bands are of height above ground where known (else above the lowest stem point): a
    stem merged with a crown then gives stem-shaped pieces below and blobs above, tested
    one by one and joined again along their axis. ``band_m: None`` returns ``pts``."""
    if band_m is None:
        return pts
    base = pts[:, 2] - np.nanmin(pts[:, 2])
    if height_m is not None:
        hs = height_m.astype(np.float64)
        base = np.where(np.isfinite(hs), hs, base)
    band = np.floor(np.maximum(base, 0.0) / band_m)
    out = pts.copy()
    out[:, 2] += band * (10.0 * band_m + 10.0 * cluster_distance_m)  # bands never touch
    return out


class _LazySight:
    """The scan's :class:`_SightIndex`, built on first use (by either line-of-sight test)."""

    def __init__(self, xyz: np.ndarray, origin: Any) -> None:
        self._xyz, self._origin, self._index = xyz, origin, None

    @property
    def index(self) -> _SightIndex:
        if self._index is None:
            self._index = _SightIndex.build(self._xyz, self._origin)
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
) -> tuple[np.ndarray, np.ndarray, int]:
    """Label the points of each kept stem that the network missed.

    Every piece of a kept stem (its points in one band of ``band_m`` of height above
    ground) gives a cylinder: its principal axis through its centroid, a radius equal to
    the median distance of its points from that axis plus ``radius_tolerance_m``, from
    ``extend_m`` below its lowest to ``extend_m`` above its highest point. Valid points
    that are not stem and fall inside become stem points of that stem, unless they are
    ground points lower than ``foot_min_height_m`` above the ground (``None``: no ground
    point joins; without heights no ground point joins either).
    Returns the new labels, the new instance ids and the number of points added.
    """
    from scipy.spatial import cKDTree

    if not radius_tolerance_m >= 0 or not extend_m >= 0:
        raise ConfigError(
            f"refinement.radius_tolerance_m={radius_tolerance_m!r} and "
            f"refinement.extend_m={extend_m!r}: expected numbers >= 0"
        )
    label = np.asarray(stem_label, dtype=np.uint8).copy()
    inst = np.asarray(stem_instance, dtype=np.uint32).copy()
    sel = np.flatnonzero(inst > 0)
    if sel.size == 0:
        return label, inst, 0
    valid = np.all(np.isfinite(xyz), axis=1)
    free = valid & (label == 0)
    if ground is not None:
        is_ground = np.asarray(ground, dtype=bool)
        if foot_min_height_m is None or height_m is None:
            free &= ~is_ground
        else:
            # The ground filter's threshold (0.3 m for CSF) takes the foot of every stem:
            # inside a kept stem's cylinder, ground points above the cloth join the stem.
            hag = np.asarray(height_m, dtype=np.float64)
            with np.errstate(invalid="ignore"):
                free &= ~is_ground | (hag >= float(foot_min_height_m))
    cand = np.flatnonzero(free)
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
    feats = instance_features(xyz[sel], piece.astype(np.int64))
    order = np.argsort(piece, kind="stable")
    bounds = np.searchsorted(piece[order], np.arange(feats["n"].size + 1))
    tree = cKDTree(xyz[cand, :2])
    added = 0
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
        near = tree.query_ball_point(c[:2], reach)
        if not near:
            continue
        idx = cand[np.asarray(near, dtype=np.int64)]
        idx = idx[(xyz[idx, 2] >= zlo) & (xyz[idx, 2] <= zhi) & (label[idx] == 0)]
        q = xyz[idx] - c
        d = np.linalg.norm(q - np.outer(q @ a, a), axis=1)
        hit = idx[d <= radius + radius_tolerance_m]
        label[hit] = 1
        inst[hit] = inst[members[0]]
        added += int(hit.size)
    log.info("stem completion: %d points added to %d stems", added, int(np.unique(inst[sel]).size))
    return label, inst, added
