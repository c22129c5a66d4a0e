"""Reprojection of cube-face predictions onto the scan's points (paper section 2.3).

The U-Net predicts a stem probability for every pixel of every written cube face
(``results/predictions/{dataset}/{scan}.zarr``). This module carries those
probabilities back to the points that fell into the pixels
(``results/faces/{scan}.zarr`` tells, per view, which face and pixel each point
fell in), averages them over the views, thresholds them and writes the labelled
scan through :mod:`cubeseg.io.lasout`.

Two modes (config ``reprojection.mode``):

``pixel``
    The paper's rule: every point of a pixel takes that pixel's probability,
    including the points hidden behind the pixel's nearest point.
``depth``
    Ours: a point takes its pixel's probability in a view only when it lies at
    the depth the pixel shows, ``range <= depth * (1 + depth_tolerance)``.
    A point hidden behind the nearest point in every view that saw it takes the
    mean probability of its ``neighbours`` nearest 3D neighbours among the
    directly labelled points.

See ``docs/reprojection.md`` for the exact rules and the output format.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from cubeseg import kernels
from cubeseg.errors import ConfigError
from cubeseg.io.formats import GRID_FORMATS, SCAN_SUFFIXES
from cubeseg.io.lasout import write_labeled_las
from cubeseg.io.stores import (
    check_faces_match_spherical,
    invalid,
    open_faces,
    open_predictions,
    open_spherical,
    read_ground,
)
from cubeseg.memory import keep_freed, trim
from cubeseg.pointcloud.arrays import finite_rows, grouped
from cubeseg.progress import Progress

__all__ = ["MODES", "reproject_probabilities", "label_scan"]

logger = logging.getLogger(__name__)

#: Valid values of ``reprojection.mode``.
MODES: tuple[str, ...] = ("pixel", "depth")

#: Hidden points queried against the KD-tree per block (bounds the query's memory).
_QUERY_BLOCK = 1 << 20
#: Donors (directly labelled points) per slab of the hidden points' neighbour search (bounds
#: the memory of its k-d tree: about 36 bytes per donor, 0.7 GB for a slab).
_SLAB_DONORS = 20_000_000
#: Margin (m) of a slab's donors around it.
_BORROW_MARGIN = 0.5
#: Points per block of a view's face/pixel arrays (bounds the per-view temporaries); a
#: multiple of the faces store's chunks of 1 M points.
_VIEW_BLOCK = 4_000_000
#: The spherical Parquet's columns that reprojection reads.
_COLUMNS = ("range", "x", "y", "z", "valid")

#: Freed memory a reprojection job keeps for its next arrays (:func:`cubeseg.memory.keep_freed`):
#: about what 22 M points free between two steps; beyond it the rest goes back.
_KEEP_FREED = 1_500_000_000
#: Scans above this many points keep nothing: their arrays leave holes in the heap that the
#: next, larger ones cannot use (at 99.4 M points the job's peak rose from 5.41 to 6.39 GB).
_KEEP_FREED_POINTS = 30_000_000


def _check_mode(mode: str) -> None:
    if mode not in MODES:
        raise ConfigError(
            f"reprojection.mode is {mode!r}; expected one of {', '.join(MODES)}. "
            "Set reprojection: {mode: depth} (ours) or {mode: pixel} (the paper's) in the config."
        )


def _as_int(values: Any, dtype: type[np.integer], name: str) -> np.ndarray:
    """``values`` as a contiguous array of ``dtype``; a value that does not fit raises."""
    a = np.asarray(values)
    if a.dtype == dtype:
        return np.ascontiguousarray(a)
    if a.dtype.kind not in "iu":
        raise ValueError(f"{name} has dtype {a.dtype}; expected integers ({np.dtype(dtype)})")
    info = np.iinfo(dtype)
    if a.size and (int(a.min()) < info.min or int(a.max()) > info.max):
        raise ValueError(f"{name} holds values outside {np.dtype(dtype)}'s range")
    return a.astype(dtype)


def _reproject(
    face: Any,
    pixel: Any,
    rng: np.ndarray,
    depth: Any,
    prob: Any,
    *,
    xyz: np.ndarray | None,
    mode: str,
    depth_tolerance: float,
    neighbours: int,
    finite: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """Core of :func:`reproject_probabilities`; also returns counts for the log. ``finite``:
    :func:`finite_rows` of ``xyz`` when the caller has it."""
    _check_mode(mode)
    if depth_tolerance <= 0 or not np.isfinite(depth_tolerance):
        raise ConfigError(
            f"reprojection.depth_tolerance is {depth_tolerance!r}; expected a number > 0 "
            "(a relative range tolerance, e.g. 0.05 for 5 %)."
        )
    if int(neighbours) < 1:
        raise ConfigError(
            f"reprojection.neighbours is {neighbours!r}; expected an integer >= 1 (e.g. 8)."
        )
    neighbours = int(neighbours)

    n_v, n = (int(s) for s in face.shape)
    if tuple(pixel.shape) != (n_v, n):
        raise ValueError(f"face has shape {face.shape} but pixel has shape {pixel.shape}")
    rng = np.asarray(rng)
    if rng.shape != (n,):
        raise ValueError(f"rng has shape {rng.shape}; expected ({n},) like face's second axis")
    if tuple(depth.shape) != tuple(prob.shape) or len(depth.shape) != 4:
        raise ValueError(
            f"depth {depth.shape} and prob {prob.shape} must both be (V, F, S, S) and equal"
        )
    if int(depth.shape[0]) != n_v:
        raise ValueError(f"depth has {depth.shape[0]} views but face has {n_v}")
    if mode == "depth" and xyz is None:
        raise ValueError("depth mode needs xyz (N, 3) to label hidden points by 3D neighbours")
    if xyz is not None and np.shape(xyz) != (n, 3):
        raise ValueError(f"xyz has shape {np.shape(xyz)}; expected ({n}, 3)")
    if n_v > 255:
        raise ValueError(f"{n_v} views do not fit n_views (uint8); at most 255 are supported")

    _, n_f, s, s2 = (int(x) for x in depth.shape)
    face_pixels = s * s2
    factor = 1.0 + float(depth_tolerance)

    prob_sum = np.zeros(n, dtype=np.float64)
    n_direct = np.zeros(n, dtype=np.uint8)
    n_views = np.zeros(n, dtype=np.uint8)
    for v in range(n_v):
        prob_v = np.ascontiguousarray(prob[v], dtype=np.float32).reshape(-1)
        depth_v = (
            np.ascontiguousarray(depth[v], dtype=np.float32).reshape(-1)
            if mode == "depth"
            else None
        )
        # points in blocks (bounded temporaries); one pass of the C kernel per block
        for start in range(0, n, _VIEW_BLOCK):
            stop = min(start + _VIEW_BLOCK, n)
            bad = kernels.gather(
                _as_int(face[v, start:stop], np.int8, "face"),
                _as_int(pixel[v, start:stop], np.int32, "pixel"),
                np.ascontiguousarray(rng[start:stop], dtype=np.float64),
                prob_v,
                depth_v,
                factor,
                face_pixels,
                prob_sum[start:stop],
                n_direct[start:stop],
                n_views[start:stop],
            )
            if bad:
                raise ValueError(
                    f"view {v}: face/pixel indices out of range for {n_f} faces of {s}x{s2} pixels"
                )

    stem_prob = np.full(n, np.nan, dtype=np.float32)
    direct = n_direct > 0
    stem_prob[direct] = (prob_sum[direct] / n_direct[direct]).astype(np.float32)
    del prob_sum
    hidden = (n_views > 0) & ~direct
    counts = {
        "n_points": n,
        "n_seen": int(np.count_nonzero(n_views)),
        "n_direct": int(np.count_nonzero(direct)),
        "n_hidden": int(np.count_nonzero(hidden)),
        "n_filled": 0,
        "n_tied": 0,
    }
    if mode == "depth" and counts["n_hidden"] > 0:
        assert xyz is not None
        xyz = np.asarray(xyz, dtype=np.float64)
        if finite is None:
            finite = finite_rows(xyz)
        direct &= finite  # the donors
        takers = np.flatnonzero(hidden & finite)
        n_donors = int(np.count_nonzero(direct))
        if n_donors == 0 or takers.size == 0:
            logger.warning(
                "%d hidden points but %d directly labelled points with finite coordinates: "
                "hidden points stay unlabelled (NaN)",
                takers.size,
                n_donors,
            )
        else:
            k = min(neighbours, n_donors)
            stem_prob[takers], counts["n_tied"] = _borrow(xyz, direct, takers, stem_prob, k)
            counts["n_filled"] = int(takers.size)
    return stem_prob, n_views, counts


def _borrow(
    xyz: np.ndarray, is_donor: np.ndarray, takers: np.ndarray, stem_prob: np.ndarray, k: int
) -> tuple[np.ndarray, int]:
    """The mean ``stem_prob`` of each taker's ``k`` nearest donors (the points ``is_donor``;
    3D, Euclidean); where donors tie at the k-th distance, the mean over all of them (so the
    answer does not depend on how a KD-tree orders ties). Returns float32, one per taker,
    and the number of takers with such a tie.

    With at most ``_SLAB_DONORS`` donors, one k-d tree (:class:`cubeseg.kernels.KDTree`:
    exact, built and queried on the kernels' threads) over all of them answers every taker.
    Beyond, the scan is cut into slabs of x holding at most ``_SLAB_DONORS`` donors each; a
    slab's
    takers are answered from a KD-tree of the donors within ``_BORROW_MARGIN`` of the slab.
    A taker whose k-th distance there is not below its distance to the margin's edge (a
    nearer donor could lie beyond) has its k nearest donors within that distance: all the
    takers left over are answered from one more tree, of the donors in the cubes of that
    size around them. The answer is the one of a single tree over all donors; the memory
    is that of one slab's tree (and of the leftovers' cubes) and 4 bytes per donor."""
    n = xyz.shape[0]
    out = np.empty(takers.size, dtype=np.float32)
    tied = np.zeros(takers.size, dtype=bool)
    n_donors = int(np.count_nonzero(is_donor))
    k = min(k, n_donors)
    if n_donors <= _SLAB_DONORS:  # one tree over every donor
        donors = np.flatnonzero(is_donor)
        everyone = np.arange(takers.size)
        _borrow_from(xyz, donors, stem_prob[donors], takers, everyone, k, out, tied, None)
        return out, int(np.count_nonzero(tied))
    step = max(1, n // 400_000)
    sample = np.flatnonzero(is_donor[::step]) * step
    n_slabs = max(1, -(-n_donors // _SLAB_DONORS))
    edges = np.quantile(xyz[sample, 0], np.arange(1, n_slabs) / n_slabs)
    edges = np.r_[-np.inf, np.unique(edges), np.inf]
    d_order, d_start = _donors_by_slab(xyz, is_donor, edges)
    t_slab = np.searchsorted(edges, xyz[takers, 0], side="right") - 1
    left: list[np.ndarray] = []
    bound: list[np.ndarray] = []
    for s in range(edges.size - 1):
        todo = np.flatnonzero(t_slab == s)
        if todo.size == 0:
            continue
        lo, hi = edges[s] - _BORROW_MARGIN, edges[s + 1] + _BORROW_MARGIN
        first = max(int(np.searchsorted(edges, lo, side="right")) - 1, 0)
        last = min(int(np.searchsorted(edges, hi, side="right")), edges.size - 1)
        cand = d_order[d_start[first] : d_start[last]]
        x = xyz[cand, 0]
        cand = cand[(x >= lo) & (x <= hi)]
        del x
        reach = _borrow_from(xyz, cand, stem_prob[cand], takers, todo, k, out, tied, (lo, hi))
        left.append(todo[reach >= 0])
        bound.append(reach[reach >= 0])
        del cand
    rest = np.concatenate(left) if left else np.empty(0, dtype=np.int64)
    if rest.size:
        r = np.concatenate(bound)
        near = _in_cubes(xyz, d_order, xyz[takers[rest]], r)
        del d_order
        logger.info(
            "%d hidden points have a neighbour beyond their slab's margin: %d donors near them",
            rest.size, near.size,
        )  # fmt: skip
        reach = _borrow_from(xyz, near, stem_prob[near], takers, rest, k, out, tied, None)
        assert not (reach >= 0).any()
    return out, int(np.count_nonzero(tied))


def _donors_by_slab(
    xyz: np.ndarray, is_donor: np.ndarray, edges: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The donors' point indices by slab of x (``edges[s] <= x < edges[s + 1]``), in point
    order within a slab (:func:`cubeseg.pointcloud.arrays.grouped`), and each slab's first
    position."""
    n = xyz.shape[0]

    def blocks() -> Iterator[tuple[np.ndarray, np.ndarray]]:
        for s in range(0, n, _QUERY_BLOCK):
            idx = s + np.flatnonzero(is_donor[s : s + _QUERY_BLOCK])
            yield idx, np.searchsorted(edges, xyz[idx, 0], side="right") - 1

    return grouped(blocks, edges.size - 1, np.int32 if n < 2**31 else np.int64)


def _borrow_from(
    xyz: np.ndarray,
    donors: np.ndarray,
    donor_prob: np.ndarray,
    takers: np.ndarray,
    which: np.ndarray,
    k: int,
    out: np.ndarray,
    tied: np.ndarray,
    slab: tuple[float, float] | None,
) -> np.ndarray:
    """:func:`_borrow` for ``takers[which]`` from ``donors``: all donors within x of ``slab``
    (``None``: all that can be nearest). Writes ``out[which]`` and ``tied[which]`` where the
    answer is sure; returns, per taker, -1 there and elsewhere the radius that holds its
    k nearest donors (inf when fewer than k donors were given)."""
    reach = np.full(which.size, -1.0)
    if donors.size < k:
        reach[:] = np.inf
        return reach
    tree = kernels.KDTree(xyz[donors], copy=False)  # a fresh array, sorted in place
    kq = min(k + 1, donors.size)  # one more, to see a tie at the k-th distance
    for start in range(0, which.size, _QUERY_BLOCK):
        block = which[start : start + _QUERY_BLOCK]
        p = np.ascontiguousarray(xyz[takers[block]])
        dist, nn = tree.query(p, kq)
        dist, nn = dist.reshape(p.shape[0], kq), nn.reshape(p.shape[0], kq)
        if slab is None:
            good = np.ones(p.shape[0], dtype=bool)
        else:
            good = dist[:, k - 1] < np.minimum(p[:, 0] - slab[0], slab[1] - p[:, 0])
        reach[start : start + block.size][~good] = dist[~good, k - 1]
        prob = _mean_of(donor_prob[nn[:, :k]], None)
        if kq > k:  # ties at the k-th distance: the mean over every donor at that distance
            tie = np.flatnonzero(good & (dist[:, k] == dist[:, k - 1]))
            tied[block[tie]] = True
            prob[tie] = _tied_means(tree, donors.size, donor_prob, p[tie], dist[tie, k - 1], kq)
        out[block[good]] = prob[good].astype(np.float32)
    return reach


def _in_cubes(
    xyz: np.ndarray, donors: np.ndarray, centre: np.ndarray, half: np.ndarray
) -> np.ndarray:
    """The donors (point indices) within the cube of half side ``half[i]`` around some
    ``centre[i]`` (all of them where a half side is infinite), found through a grid of the
    cells the cubes overlap."""
    if not np.isfinite(half).all():
        return donors.copy()
    lo = (centre - half[:, None]).min(axis=0)
    hi = (centre + half[:, None]).max(axis=0)
    cell = max(float(np.cbrt((hi - lo).prod() / (1 << 24))), 2 * float(np.median(half)), 1e-3)
    shape = (np.floor((hi - lo) / cell) + 1).astype(np.int64)
    mark = np.zeros(tuple(shape), dtype=bool)
    c0 = np.floor((centre - half[:, None] - lo) / cell).astype(np.int64)
    c1 = np.floor((centre + half[:, None] - lo) / cell).astype(np.int64)
    for a, b in zip(c0, c1, strict=True):
        mark[a[0] : b[0] + 1, a[1] : b[1] + 1, a[2] : b[2] + 1] = True
    keep = np.zeros(donors.size, dtype=bool)
    for s in range(0, donors.size, _QUERY_BLOCK):
        c = np.floor((xyz[donors[s : s + _QUERY_BLOCK]] - lo) / cell)
        inside = ((c >= 0) & (c < shape)).all(axis=1)
        ci = np.where(inside[:, None], c, 0).astype(np.int64)
        keep[s : s + _QUERY_BLOCK] = inside & mark[ci[:, 0], ci[:, 1], ci[:, 2]]
    return donors[keep]


def _tied_means(
    tree: kernels.KDTree,
    n_donors: int,
    donor_prob: np.ndarray,
    p: np.ndarray,
    dk: np.ndarray,
    k: int,
) -> np.ndarray:
    """Per point ``p[i]``, the mean ``donor_prob`` of every donor at distance ``<= dk[i]``
    (``dk`` the k-th distance a query gave), so the k nearest and every donor tied with the
    k-th are taken, however many: queries for 4 times more neighbours until the farthest
    returned lies beyond ``dk`` (or every donor was returned)."""
    means = np.empty(p.shape[0], dtype=np.float64)
    todo = np.arange(p.shape[0])
    while todo.size:
        k = min(4 * k, n_donors)
        dist, nn = tree.query(p[todo], k)
        dist, nn = dist.reshape(todo.size, k), nn.reshape(todo.size, k)
        use = dist <= dk[todo, None]
        done = ~use[:, -1] | (k == n_donors)
        means[todo[done]] = _mean_of(donor_prob[nn[done]], use[done])
        todo = todo[~done]
    return means


def _mean_of(values: np.ndarray, use: np.ndarray | None) -> np.ndarray:
    """Per row, the mean of ``values[use]`` (all of a row with ``use`` None) in float64,
    summed in sorted order: the same whatever order a KD-tree returned equally distant
    neighbours in. Sorted in the values' own dtype (float32: the same order as in float64,
    to which it converts exactly)."""
    v = values if use is None else np.where(use, values, values.dtype.type(0))
    v = np.sort(v, axis=1).astype(np.float64)
    return v.sum(axis=1) / (v.shape[1] if use is None else use.sum(axis=1))


def reproject_probabilities(
    face: np.ndarray,
    pixel: np.ndarray,
    rng: np.ndarray,
    depth: np.ndarray,
    prob: np.ndarray,
    *,
    xyz: np.ndarray | None = None,
    mode: str = "depth",
    depth_tolerance: float = 0.05,
    neighbours: int = 8,
) -> tuple[np.ndarray, np.ndarray]:
    """Carry per-pixel stem probabilities back to the points.

    Parameters
    ----------
    face
        (V, N) int8, per view the index of the written face each point fell on,
        -1 when on no written face (or invalid). A Zarr array works too: it is read
        one view at a time.
    pixel
        (V, N) int32, ``row * S + col`` of the point's pixel, -1 where ``face`` is -1.
    rng
        (N,) float32 range of each point from the scanner (m), the Parquet ``range``.
    depth
        (V, F, S, S) float32 nearest range per pixel (m), NaN where empty.
    prob
        (V, F, S, S) float32 stem probability per pixel, NaN where empty.
    xyz
        (N, 3) float64 scanner-centred coordinates; needed in ``depth`` mode to
        label hidden points from their 3D neighbours.
    mode
        ``"pixel"`` (the paper: every point of a pixel takes its probability) or
        ``"depth"`` (a point takes it only if ``rng <= depth * (1 + depth_tolerance)``).
    depth_tolerance
        Relative range tolerance of ``depth`` mode (> 0).
    neighbours
        Number of nearest directly labelled 3D neighbours whose mean labels a
        hidden point in ``depth`` mode.

    Returns
    -------
    stem_prob
        (N,) float32 in [0, 1]; NaN for points that no view labelled (on no
        written face, or hidden with no labelled point to borrow from).
    n_views
        (N,) uint8, number of views in which the point lies on a written face
        (hidden points count as seen).

    Raises
    ------
    ConfigError
        Unknown ``mode`` (the message lists the valid ones), ``depth_tolerance``
        <= 0 or ``neighbours`` < 1.
    ValueError
        Arrays of inconsistent shapes, or ``depth`` mode without ``xyz``.

    Notes
    -----
    Per view: a point on face ``f`` at pixel ``p`` reads ``prob[v, f].flat[p]``.
    It is *directly labelled* in that view when that probability is finite and,
    in ``depth`` mode, ``rng <= depth[v, f].flat[p] * (1 + depth_tolerance)``
    (compared in float64; the pixel's winning point always passes). A point's
    ``stem_prob`` is the mean over the views that directly labelled it.
    In ``depth`` mode a point that lies on a written face in at least one view
    but is directly labelled in none (hidden behind the pixel's winner every
    time) takes the unweighted mean ``stem_prob`` of its ``min(neighbours, M)``
    nearest neighbours (Euclidean, in ``xyz``) among the M directly labelled
    points; where several are at the k-th distance, the mean of all the points at
    that distance or nearer (the answer never depends on the order in which a search
    meets equally distant points). In ``pixel`` mode there are no hidden
    points (a NaN pixel probability leaves its points NaN).

    Memory, for N points (views are processed one at a time, so V does not
    multiply it): ``14 N`` bytes of result/accumulator arrays (float64 sum,
    float32 result, two uint8 counts), 13 bytes per point of a block of 4 M points
    while a view goes through :func:`cubeseg.kernels.gather`, then in ``depth`` mode
    4 bytes per directly labelled point (their indices) and one KD-tree at a time (about
    36 bytes per donor it holds): over all of them up to 20 M, else over a slab of at most
    20 M and its margin, and once over those in the cubes around the hidden points that
    need more (see ``_borrow``; this second tree grows with the scan's isolated hidden
    points). Time is dominated by the trees' builds and the hidden points' queries (both on
    the kernels' threads).
    """
    stem_prob, n_views, _ = _reproject(
        face,
        pixel,
        rng,
        depth,
        prob,
        xyz=xyz,
        mode=mode,
        depth_tolerance=depth_tolerance,
        neighbours=neighbours,
    )
    return stem_prob, n_views


def _points(cols: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xyz, range, valid) of the spherical Parquet's columns (read with ``xyz=True``);
    invalid points' xyz are NaN."""
    valid = np.asarray(cols.pop("valid"), dtype=bool)
    xyz = cols.pop("xyz")
    rng = np.asarray(cols.pop("range"), dtype=np.float32)
    xyz[~valid] = np.nan  # invalid points never donate to hidden points
    return xyz, rng, valid


def _refine(
    xyz: np.ndarray,
    stem_label: np.ndarray,
    height: np.ndarray | None,
    ground: np.ndarray | None,
    refinement: Mapping[str, Any] | None,
    finite: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """The 3D refinement and, when configured, the completion (:mod:`cubeseg.pointcloud.refine`).

    ``refinement`` None: no shape tests, every cluster of stem points is an instance and
    nothing is completed. ``ground`` (or None) are the points the completion must not label.
    """
    from cubeseg.pointcloud.refine import (
        COMPLETE_DEFAULTS,
        REFINE_DEFAULTS,
        complete_stems,
        refine_stems,
    )

    if refinement is None:
        settings = {"min_points": 1, "min_height_m": 0.0, "max_tilt_deg": 90.0,
                    "min_elongation": 1.0, "max_base_height_m": None,
                    "join_distance_m": None, "band_m": None, "occluded_base": False,
                    "open_top_share": None}  # fmt: skip
    else:
        settings = dict(refinement)
    complete = bool(settings.pop("complete", refinement is not None))
    completion = {k: settings.pop(k, v) for k, v in COMPLETE_DEFAULTS.items()}
    stem_label, stem_instance, counts = refine_stems(
        xyz, stem_label, height_m=height, finite=finite, **settings
    )
    counts["completed"] = 0
    if complete:
        trim()  # the refinement's freed temporaries
        stem_label, stem_instance, counts["completed"] = complete_stems(
            xyz,
            stem_label,
            stem_instance,
            ground=ground,
            height_m=height,
            band_m=settings.get("band_m", REFINE_DEFAULTS["band_m"]),
            in_place=True,  # refine_stems' own arrays: no copies
            finite=finite,
            **completion,
        )
    return stem_label, stem_instance, counts


def label_scan(
    spherical_parquet: str | os.PathLike[str],
    faces_zarr: str | os.PathLike[str],
    predictions_zarr: str | os.PathLike[str],
    scan_path: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    *,
    mode: str = "depth",
    depth_tolerance: float = 0.05,
    threshold: float = 0.5,
    neighbours: int = 8,
    engine: str = "auto",
    scan_index: int | None = None,
    ground_parquet: str | os.PathLike[str] | None = None,
    forbid_ground: bool = True,
    refinement: Mapping[str, Any] | None = None,
    las_classes: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Label every point of a scan from its face predictions and write the labelled LAZ.

    Parameters
    ----------
    spherical_parquet
        ``results/spherical/{scan}.parquet`` (columns ``range, x, y, z, valid`` are read).
    faces_zarr
        ``results/faces/{scan}.zarr`` (``face``, ``pixel``, ``depth`` are read).
    predictions_zarr
        ``results/predictions/{dataset}/{scan}.zarr`` (``prob`` is read).
    scan_path
        The source scan (LAS/LAZ, E57 or PTX) whose points are copied to the output.
    out_path
        Labelled LAZ (``results/labeled/{dataset}/{scan}.laz``), written atomically.
    mode, depth_tolerance, neighbours
        See :func:`reproject_probabilities` (config ``reprojection``).
    threshold
        ``stem_label = stem_prob >= threshold`` (NaN -> 0).
    engine
        ``"auto"``, ``"laspy"`` or ``"pdal"``, see :func:`cubeseg.io.lasout.write_labeled_las`.
    scan_index
        Which scan of a multi-scan E57/PTX source (config ``scans.NAME.scan_index``);
        unused for LAS/LAZ. The LAS intensity of an E57/PTX source is scaled with the
        min/max of the Parquet's ``intensity`` column (see
        :func:`cubeseg.io.lasout.intensity_to_u16`).
    ground_parquet
        ``results/ground/{scan}.parquet``: with ``forbid_ground`` (config
        ``ground.forbid_stem``) its ground points get ``stem_label = 0`` whatever their
        probability (``stem_prob`` keeps the network's value); its heights above ground
        feed the refinement's base test.
    forbid_ground
        See ``ground_parquet``.
    refinement
        Settings of :func:`cubeseg.pointcloud.refine.refine_stems` and, with ``complete`` (default
        true), of :func:`cubeseg.pointcloud.refine.complete_stems` (config ``refinement``, without
        ``enabled``), or ``None``: then every cluster of stem points is an instance and
        nothing is completed. Either way the instances are written as ``stem_instance``
        (uint32, 0 = not stem).
    las_classes
        Config ``reprojection.las_classes``: the LAS classes written (ground from
        ``ground_parquet``), see :func:`cubeseg.io.lasout.write_labeled_las`; None leaves
        ``classification`` as in the source.

    Returns
    -------
    dict
        ``out`` (path), ``mode``, ``threshold``, ``n_points``, ``n_seen`` (on a
        written face in some view), ``n_direct`` (directly labelled), ``n_hidden``,
        ``n_filled`` (hidden points labelled from neighbours), ``n_tied`` (those of them with
        neighbours tied at the k-th distance), ``n_ground_unlabelled``
        (stem at the threshold but ground), ``n_stem``, ``n_instances`` and the
        refinement's counts (``refine_*``).

    Raises
    ------
    FormatError
        A store or the Parquet lacks an array/column, or the three do not belong
        together (scan, face size, faces, views, number of points); the message
        names both files.
    ConfigError
        Unknown mode or engine, bad tolerance/threshold.

    Notes
    -----
    Memory for N points: the Parquet columns (``29 N`` bytes: float32 range,
    float64 x/y/z, bool valid), the per-point face/pixel of one view at a time
    (``5 N``), the working arrays of :func:`reproject_probabilities` and its
    KD-trees (see there) and the output columns (``10 N``). The LAZ is then streamed in
    chunks of 1 M points. Up to 30 M points, up to 1.5 GB of freed memory is kept for the
    next arrays; Arrow's pool and the rest of the heap are given back between the steps
    (:func:`cubeseg.memory.keep_freed`, :func:`cubeseg.memory.trim`). Measured: 2.38-2.40 GB
    (``ru_maxrss``) for a 21.7 M-point scan, 5.20 GB (Snakemake's ``max_rss``; 5.55 GB
    ``ru_maxrss``) for a 99.4 M-point one, the peaks in the neighbour search and in the 3D
    refinement and completion (docs/performance.md).
    """
    _check_mode(mode)
    if not 0.0 <= float(threshold) <= 1.0:
        raise ConfigError(
            f"reprojection.threshold is {threshold!r}; expected a number in [0, 1] (e.g. 0.5)."
        )
    sph = open_spherical(spherical_parquet, columns=_COLUMNS)
    with keep_freed(_KEEP_FREED if sph.n_points <= _KEEP_FREED_POINTS else 0):
        steps = Progress(f"reproject {Path(out_path).name}", 4, unit="steps", logger=logger)
        steps.update(0, note="reading the spherical Parquet and the stores")
        cols = sph.read(_COLUMNS, xyz=True)
        faces = open_faces(faces_zarr, ("face", "pixel", "depth"))
        pred = open_predictions(predictions_zarr, faces, faces_zarr)
        check_faces_match_spherical(faces, faces_zarr, sph)

        xyz, rng, valid = _points(cols)
        finite = finite_rows(xyz)  # once for every step

        steps.update(1, note="the views' probabilities and the hidden points' neighbours")
        stem_prob, n_views, counts = _reproject(
            faces["face"],
            faces["pixel"],
            rng,
            faces["depth"][...],
            pred["prob"][...],
            xyz=xyz,
            mode=mode,
            depth_tolerance=depth_tolerance,
            neighbours=neighbours,
            finite=finite,
        )
        del rng
        trim()  # the views' and the neighbour search's freed temporaries
        bad = int(np.count_nonzero(n_views[~valid]))
        if bad:
            raise invalid(
                "faces", faces_zarr,
                f"it puts {bad} points on a face that the spherical Parquet {spherical_parquet} "
                "marks invalid (out of step)",
            )  # fmt: skip
        with np.errstate(invalid="ignore"):
            stem_label = (stem_prob >= float(threshold)).astype(np.uint8)  # NaN -> 0
        stem_label[n_views == 0] = 0
        counts["n_ground_unlabelled"] = 0
        height = None
        ground = None
        if ground_parquet is not None:
            ground, height = read_ground(ground_parquet, sph.n_points)
            trim()  # what the Parquet read left in Arrow's pool and the heap
            if forbid_ground:
                counts["n_ground_unlabelled"] = int(np.count_nonzero(stem_label[ground]))
                stem_label[ground] = 0
        keep_off = ground if (ground_parquet is not None and forbid_ground) else None
        steps.update(1, note="the 3D refinement")
        stem_label, stem_instance, refine_counts = _refine(
            xyz, stem_label, height, keep_off, refinement, finite
        )
        del xyz, height, finite
        counts.update({f"refine_{k}": v for k, v in refine_counts.items()})
        counts["n_instances"] = refine_counts["kept"]
        counts["n_stem"] = int(np.count_nonzero(stem_label))
        logger.info(
            "%s: %d points, %d seen, %d directly labelled, %d hidden (%d from neighbours, %d of "
            "them with neighbours tied at the k-th distance), %d stem at threshold %.3g (mode %s), "
            "%d more were ground",
            Path(scan_path).name,
            counts["n_points"],
            counts["n_seen"],
            counts["n_direct"],
            counts["n_hidden"],
            counts["n_filled"],
            counts["n_tied"],
            counts["n_stem"],
            threshold,
            mode,
            counts["n_ground_unlabelled"],
        )
        limits = None
        if SCAN_SUFFIXES.get(Path(scan_path).suffix.lower()) in GRID_FORMATS:
            limits = sph.intensity_limits()
        steps.update(1, note="writing the labelled LAZ")
        write_labeled_las(
            scan_path,
            out_path,
            {
                "stem_prob": stem_prob,
                "stem_label": stem_label,
                "n_views": n_views,
                "stem_instance": stem_instance,
            },
            engine=engine,
            scan_index=scan_index,
            intensity_limits=limits,
            las_classes=las_classes,
            ground=ground,
        )
        steps.update(1)
        steps.close()
        return {
            "out": str(out_path),
            "mode": mode,
            "threshold": float(threshold),
            **counts,
        }
