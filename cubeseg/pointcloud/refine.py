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
so an upper piece seen through a gap in the crowns stays with its stem. With
``join_short``, pieces shorter than ``min_height_m`` that pass the tilt and elongation
tests are joined too, and pass the height test when their joined stem spans
``min_height_m``: a stem seen through gaps in the crowns as short strips, each under a
metre, is one stem, while a lone short strip is still rejected.

Points of rejected instances lose their stem label; kept instances are numbered
``1..K`` in ``stem_instance`` (uint32, 0 = not stem). ``stem_prob`` is never changed.
The tests and their thresholds are described, with the measurements that chose them, in
``docs/refinement.md``.
"""

from __future__ import annotations

import logging

import numpy as np

from cubeseg.errors import ConfigError
from cubeseg.evaluation.clustering import cluster_points
from cubeseg.pointcloud.arrays import finite_rows, positions
from cubeseg.pointcloud.complete import complete_stems
from cubeseg.pointcloud.features import instance_features
from cubeseg.pointcloud.refine_settings import COMPLETE_DEFAULTS, REFINE_DEFAULTS, RefineSettings
from cubeseg.pointcloud.sight import (
    Stations,
    _LazySight,
    _off_axis,
    _SightIndex,  # noqa: F401 - where benchmarks and tests find it
    column_end,
    line_of_sight,
    occluded_below,
    open_above,
)

__all__ = ["COMPLETE_DEFAULTS", "REFINE_DEFAULTS", "RefineSettings", "Stations",
           "complete_stems", "instance_features", "line_of_sight", "occluded_below",
           "open_above", "refine_stems"]  # fmt: skip

log = logging.getLogger(__name__)

#: Points per block where a whole-scan pass needs temporaries (bounds their memory).
_BLOCK = 1 << 20
#: Piece pairs per block of the joining (about 8 bytes each in each of a few temporaries).
_PAIRS = 1 << 22


def _join_pieces(
    feats: dict[str, np.ndarray], shaped: np.ndarray, join_m: float
) -> tuple[np.ndarray, int]:
    """Group label of every instance: stem-shaped pieces on one axis share a group.

    The pairs are tested in blocks of rows (``_PAIRS`` pairs at a time), so the memory stays
    bounded whatever the number of pieces (a plot of 100 M points has tens of thousands)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    k = shaped.size
    idx = np.flatnonzero(shaped)
    c = feats["centroid"][idx]
    a = feats["axis"][idx]
    m = idx.size
    step = max(1, _PAIRS // max(m, 1))
    pairs_i, pairs_j = [], []
    for r0 in range(0, m, step):
        r = slice(r0, min(r0 + step, m))
        # Horizontal offset of centroid j from axis i, extended to j's height (rows i).
        along = (c[None, :, 2] - c[r, None, 2]) / np.maximum(a[r, None, 2], 1e-6)
        px = c[r, None, 0] + a[r, None, 0] * along
        py = c[r, None, 1] + a[r, None, 1] * along
        link = np.hypot(c[None, :, 0] - px, c[None, :, 1] - py) <= join_m
        # ... and of centroid i from axis j, extended to i's height.
        along = (c[r, None, 2] - c[None, :, 2]) / np.maximum(a[None, :, 2], 1e-6)
        px = c[None, :, 0] + a[None, :, 0] * along
        py = c[None, :, 1] + a[None, :, 1] * along
        link &= np.hypot(c[r, None, 0] - px, c[r, None, 1] - py) <= join_m
        ii, jj = np.nonzero(link)
        keep = ii + r0 != jj
        pairs_i.append(ii[keep] + r0)
        pairs_j.append(jj[keep])
    ii = np.concatenate(pairs_i) if pairs_i else np.zeros(0, np.int64)
    jj = np.concatenate(pairs_j) if pairs_j else np.zeros(0, np.int64)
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
    settings: RefineSettings | None = None,
    *,
    height_m: np.ndarray | None = None,
    origin: np.ndarray | tuple[float, float, float] | None = None,
    finite: np.ndarray | None = None,
    stations: Stations | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Refined labels and stem instances of a labelled scan, or of a plot of several.

    Parameters
    ----------
    xyz
        ``(N, 3)`` coordinates (m, z up); NaN rows (invalid points) are never stem.
    stem_label
        ``(N,)`` 0/1 labels after reprojection (and the ground rule).
    height_m
        ``(N,)`` height above ground (``results/ground``), or ``None``: then the base
        test is skipped.
    settings
        The tests' settings (config ``refinement``), :class:`RefineSettings`; ``None``: the
        defaults. See the module docstring and :class:`RefineSettings`.
    origin
        Scanner position in the coordinates of ``xyz`` (for the line-of-sight tests), for
        a single scan; ``None``: ``(0, 0, 0)``, the scanner's own frame.
    finite
        ``(N,)`` bool, the rows of ``xyz`` with finite coordinates when the caller has them
        (:func:`cubeseg.pointcloud.arrays.finite_rows`), or ``None``: computed here.
    stations
        For a cloud of several registered scans of one plot (one frame): the origin of
        each station and the station of each point (:class:`Stations`), instead of
        ``origin``. Each station's line of sight is then looked along over its own points
        only, from its own origin; a foot counts as hidden where it is hidden from every
        station, a top as seen through where one station saw through it and no station
        has a surface there (:func:`occluded_below`, :func:`open_above`,
        docs/refinement.md). ``None``: one scan, from ``origin``.

    Raises
    ------
    ConfigError
        A setting out of its range.
    ValueError
        ``stations`` together with ``origin``, or with an index of another length than
        ``xyz``.

    Notes
    -----
    Memory: about 35 bytes per stem point for the clustering and 100 for the figures,
    plus about 200 MB of temporaries for the joining (blocks of ``_PAIRS`` piece pairs)
    and 16 bytes per pair of joined pieces; the line-of-sight
    indices, when a test needs them, about 4 bytes per point of the cloud (all stations
    together) and 8 MB per station; ``follow_top`` gathers the points around the kept
    columns in batches of about 200 MB at most.

    Returns
    -------
    (stem_label, stem_instance, counts)
        ``(N,)`` uint8 refined labels, ``(N,)`` uint32 instance ids (0 = not stem), and
        ``instances``, ``kept``, ``rejected_*`` counts per failed test, ``points_removed``.
    """
    cfg = RefineSettings() if settings is None else settings
    _check_settings(cfg)
    n = stem_label.shape[0]
    if stations is not None:
        if origin is not None:
            raise ValueError(
                "refine_stems: origin and stations given: give stations alone for a cloud of "
                "several scans (each station's origin is in stations.origins), origin alone "
                "for one scan"
            )
        stations.check_points(xyz.shape[0])
    origin = (0.0, 0.0, 0.0) if origin is None else origin
    label = np.asarray(stem_label, dtype=np.uint8).copy()
    label[~(finite_rows(xyz) if finite is None else finite)] = 0
    sel = positions(label != 0)
    counts = {"instances": 0, "kept": 0, "joined": 0, "rejected_small": 0, "rejected_height": 0,
              "rejected_tilt": 0, "rejected_elongation": 0, "rejected_base": 0,
              "kept_occluded": 0, "rejected_open_top": 0, "points_removed": 0}  # fmt: skip
    if sel.size == 0:
        return label, np.zeros(n, dtype=np.uint32), counts
    hs = None if height_m is None else height_m[sel]
    pts = _banded(xyz, sel, hs, cfg.band_m, cfg.cluster_distance_m)
    inst = cluster_points(pts, cfg.cluster_distance_m, int(cfg.min_points))
    del pts  # 24 bytes per stem point, not needed by the tests below
    feats = instance_features(xyz, inst, hs, rows=sel)
    k = feats["n"].size
    too_low, tilted, flat, high = _shape_tests(
        feats, cfg.min_height_m, cfg.max_tilt_deg, cfg.min_elongation,
        cfg.max_base_height_m if height_m is not None else None,
    )  # fmt: skip
    upright = ~(tilted | flat)
    shaped = upright & ~too_low
    group = np.arange(k)
    n_joined = 0
    joinable = upright if cfg.join_short else shaped
    if cfg.join_distance_m is not None and joinable.sum() > 1:
        group, n_joined = _join_pieces(feats, joinable, float(cfg.join_distance_m))
        if cfg.join_short:
            # A short piece is part of a stem when its group spans the height a stem is seen
            # over: a stem that occlusion and the bands cut into pieces under min_height_m.
            too_low &= _group_extent(feats, group, joinable) < cfg.min_height_m
            shaped = upright & ~too_low
    # A group of pieces is a stem when one of its pieces reaches the ground.
    grounded = np.zeros(k, dtype=bool)
    np.logical_or.at(grounded, group[shaped & ~high], True)
    sight = _LazySight(xyz, origin, finite, stations)  # built once, for both tests
    n_occluded = 0
    if cfg.occluded_base and high.any() and height_m is not None:
        hidden = _hidden_feet(sight, feats, group, shaped & ~grounded[group], cfg.occluded_share)
        grounded[group[hidden]] = True
        n_occluded = int(hidden.size)
    ok = shaped & grounded[group]
    n_open = 0
    if cfg.open_top_share is not None and ok.any():
        ended = _open_tops(
            sight, feats, group, ok, cfg.open_top_share, cfg.min_height_m,
            (xyz, sel, inst) if cfg.follow_top else None,
        )  # fmt: skip
        n_open = int(ended.size)
        ok &= ~np.isin(group, ended)
    del sight  # its indices (4 bytes a point), before the instance ids are made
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
        counts["rejected_small"], int(cfg.min_points),
    )  # fmt: skip
    return label, instance, counts


def _group_extent(
    feats: dict[str, np.ndarray], group: np.ndarray, member: np.ndarray
) -> np.ndarray:
    """Per piece: the vertical extent (m) of its group's ``member`` pieces together (its own
    extent where it is not a member)."""
    lo = feats["z_min"].astype(np.float64).copy()
    hi = feats["z_max"].astype(np.float64).copy()
    idx = np.flatnonzero(member)
    np.minimum.at(lo, group[idx], lo[idx])
    np.maximum.at(hi, group[idx], hi[idx])
    ext = hi[group] - lo[group]
    return np.where(member, ext, feats["z_extent"])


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


def _check_settings(cfg: RefineSettings) -> None:
    """Raise :class:`ConfigError` for a refinement setting out of its range."""
    if not cfg.cluster_distance_m > 0:
        raise ConfigError(f"refinement.cluster_distance_m={cfg.cluster_distance_m!r}: expected > 0")
    if int(cfg.min_points) < 1:
        raise ConfigError(f"refinement.min_points={cfg.min_points!r}: expected >= 1")
    if not 0 < cfg.max_tilt_deg <= 90:
        raise ConfigError(f"refinement.max_tilt_deg={cfg.max_tilt_deg!r}: expected 0 < tilt <= 90")
    if not cfg.min_elongation >= 1:
        raise ConfigError(f"refinement.min_elongation={cfg.min_elongation!r}: expected >= 1")
    if not cfg.min_height_m >= 0:
        raise ConfigError(f"refinement.min_height_m={cfg.min_height_m!r}: expected >= 0")
    if not 0 <= cfg.occluded_share <= 1:
        raise ConfigError(f"refinement.occluded_share={cfg.occluded_share!r}: expected 0..1")
    if cfg.open_top_share is not None and not 0 < cfg.open_top_share <= 1:
        raise ConfigError(
            f"refinement.open_top_share={cfg.open_top_share!r}: expected 0 < share <= 1, or null"
        )
    if cfg.band_m is not None and not cfg.band_m > 0:
        raise ConfigError(f"refinement.band_m={cfg.band_m!r}: expected > 0, or null")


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
    of sight below is hidden by nearer points (:func:`occluded_below`; from every station)."""
    piece = _extreme_piece(np.flatnonzero(lost), group, feats["z_min"], lowest=True)
    if piece.size == 0:
        return piece
    share = occluded_below(
        sight.indices,
        feats["centroid"][piece],
        feats["axis"][piece],
        feats["z_min"][piece],
        feats["base_height_m"][piece],
    )
    return piece[np.nan_to_num(share, nan=0.0) >= occluded_share]


def _open_tops(
    sight: _LazySight,
    feats: dict[str, np.ndarray],
    group: np.ndarray,
    ok: np.ndarray,
    open_top_share: float,
    min_height_m: float,
    pieces: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """The groups among the kept stems (``ok``, a mask of pieces) that end in free space
    (poles, posts): the top of each one's highest piece was seen through
    (:func:`open_above`).

    Only pieces at least ``min_height_m`` tall count as the highest, where a group has
    one: a short strip above them (``join_short``) shows the stem goes on, and one just
    under a tree's apex would put the test in the sky above the tree. The test starts at
    the top of the column that goes on from there: a piece of the group that starts
    within ``_COLUMN_GAP_M`` of the top lifts it to its own top (a pole cut by a height
    band into a tall piece and a strip above it ends at the strip's top; a strip under a
    tree's apex lies metres above the rest of the stem).

    With ``pieces`` (the cloud, the rows of its stem points and their pieces:
    ``follow_top``), a column the test keeps is followed on up through the cloud's
    unlabelled points (:func:`cubeseg.pointcloud.sight.column_end`); where it stands free
    and goes on, the line of sight just above where it ends is looked at in fine steps
    (a pole near the scanner, labelled up to the faces' edge, has its top above it)."""
    tall = ok & (feats["z_extent"] >= min_height_m)
    top = ok & (tall | ~np.isin(group, group[tall]))
    piece = _extreme_piece(np.flatnonzero(top), group, feats["z_max"], lowest=False)
    z_top = _column_tops(feats, group, ok, piece)
    centroid, axis = feats["centroid"][piece], feats["axis"][piece]
    ended = np.nan_to_num(open_above(sight.indices, centroid, axis, z_top)) >= open_top_share
    if pieces is not None and not ended.all():
        rest = np.flatnonzero(~ended)
        radius = _piece_radius(*pieces, feats, piece[rest])
        end, free = column_end(sight.indices, centroid[rest], axis[rest], z_top[rest], radius)
        on = free & (end > z_top[rest] + _FOLLOW_MIN_M)
        if on.any():
            i = rest[on]
            share = open_above(
                sight.indices, centroid[i], axis[i], end[on], step_m=_FINE_STEP_M,
                reach_m=_FINE_REACH_M, half_width_m=_FINE_HALF_WIDTH_M, min_known=_FINE_KNOWN,
                min_half_angle=_FINE_HALF_ANGLE,
            )  # fmt: skip
            ended[i] = np.nan_to_num(share) >= open_top_share
    return group[piece[ended]]


#: The fine look above a followed column's end (``follow_top``): samples every
#: ``_FINE_STEP_M`` up to ``_FINE_REACH_M`` above it, on a line of sight ``_FINE_HALF_WIDTH_M``
#: wide (a free column's axis is where its points are), judged where ``_FINE_KNOWN`` of
#: them lie in the field of view; a column is followed when it goes on ``_FOLLOW_MIN_M``.
_FINE_STEP_M, _FINE_REACH_M, _FINE_HALF_WIDTH_M, _FINE_KNOWN = 0.1, 1.5, 0.05, 3
#: ... and at least this half-angle (radians; three steps of a 0.1-degree scan): farther
#: away a line of 0.05 m would pass between the scan's points.
_FINE_HALF_ANGLE = np.radians(0.3)
_FOLLOW_MIN_M = 0.2


def _piece_radius(
    xyz: np.ndarray,
    rows: np.ndarray,
    inst: np.ndarray,
    feats: dict[str, np.ndarray],
    piece: np.ndarray,
) -> np.ndarray:
    """``(len(piece),)`` the median horizontal distance of each piece's points (``rows`` of
    ``xyz``, of piece ``inst``) from its axis at their height."""
    slot = np.full(feats["n"].size, -1, dtype=np.int64)
    slot[piece] = np.arange(piece.size)
    j = slot[np.where(inst >= 0, inst, 0)]
    j[inst < 0] = -1
    mine = j >= 0
    j, p = j[mine], xyz[rows[mine]]
    c, a = feats["centroid"][piece][j], feats["axis"][piece][j]
    d = _off_axis(p, c, a / np.maximum(a[:, 2:3], 1e-6))
    order = np.lexsort((d, j))
    j, d = j[order], d[order]
    first = np.searchsorted(j, np.arange(piece.size))
    n = np.bincount(j, minlength=piece.size)
    out = np.zeros(piece.size)
    has = n > 0
    out[has] = d[first[has] + (n[has] - 1) // 2]
    return out


#: Pieces of a stem that start within this of another's top continue its column (m; one
#: step of :func:`open_above`'s samples).
_COLUMN_GAP_M = 0.5


def _column_tops(
    feats: dict[str, np.ndarray], group: np.ndarray, ok: np.ndarray, piece: np.ndarray
) -> np.ndarray:
    """Per piece of ``piece`` (one per group): the top of the column that goes on from its
    top through its group's ``ok`` pieces, each starting within ``_COLUMN_GAP_M`` of the
    column's top so far."""
    z_min, z_max = feats["z_min"], feats["z_max"]
    tops = z_max[piece].astype(np.float64)
    members = np.flatnonzero(ok)
    members = members[np.argsort(z_min[members], kind="stable")]
    slot = {int(g): j for j, g in enumerate(group[piece])}
    for i in members:  # by rising z_min: a column's pieces are met in its order
        j = slot.get(int(group[i]))
        if j is not None and z_min[i] <= tops[j] + _COLUMN_GAP_M and z_max[i] > tops[j]:
            tops[j] = z_max[i]
    return tops
