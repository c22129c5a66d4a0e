"""The hidden points' labels of depth-mode reprojection (:mod:`cubeseg.projection.reproject`):
the mean probability of each one's nearest directly labelled 3D neighbours, exact and with
ties at the k-th distance taken whole, in bounded memory (slabs of x)."""

from __future__ import annotations

import logging
from collections.abc import Iterator

import numpy as np

from cubeseg import kernels
from cubeseg.pointcloud.arrays import grouped

logger = logging.getLogger(__name__)

#: Hidden points queried against the KD-tree per block (bounds the query's memory).
_QUERY_BLOCK = 1 << 20
#: Donors (directly labelled points) per slab of the hidden points' neighbour search (bounds
#: the memory of its k-d tree: about 36 bytes per donor, 0.7 GB for a slab).
_SLAB_DONORS = 20_000_000
#: Margin (m) of a slab's donors around it.
_BORROW_MARGIN = 0.5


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
