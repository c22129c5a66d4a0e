"""Completion of the refined stems (:mod:`cubeseg.pointcloud.refine`): the points of each
kept stem that the network missed, within a cylinder around each of its pieces."""

from __future__ import annotations

import logging
from collections.abc import Iterator

import numpy as np

from cubeseg import kernels
from cubeseg.errors import ConfigError
from cubeseg.pointcloud.arrays import finite_rows, grouped, in_threads, positions, unique_inverse
from cubeseg.pointcloud.features import instance_features
from cubeseg.pointcloud.refine_settings import COMPLETE_DEFAULTS, REFINE_DEFAULTS

__all__ = ["complete_stems"]

log = logging.getLogger(__name__)

#: Points per block where a whole-scan pass needs temporaries (bounds their memory).
_BLOCK = 1 << 20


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
    sel = positions(inst > 0)
    if sel.size == 0:
        return label, inst, 0
    free = _free_points(xyz, label, finite, ground, height_m, foot_min_height_m)
    if not free.any():
        return label, inst, 0
    piece = _pieces(xyz, inst, sel, height_m, band_m)
    feats = instance_features(xyz, piece, rows=sel)
    order = np.argsort(piece, kind="stable")
    bounds = np.zeros(feats["n"].size + 1, dtype=np.int64)
    np.cumsum(np.bincount(piece, minlength=feats["n"].size), out=bounds[1:])
    del piece
    cyl = []  # per piece: its stem, axis point and direction, radius, z range, reach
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
        cyl.append((inst[members[0]], c, a, radius, zlo, zhi, reach))
    del order
    grid = _DiskGrid(xyz, free, np.array([c[1][:2] for c in cyl]), np.array([c[6] for c in cyl]))
    del free
    added = 0
    for p, (stem, c, a, radius, zlo, zhi, _reach) in enumerate(cyl):
        idx = grid.within(p)
        if idx.size == 0:
            continue
        idx = idx[(xyz[idx, 2] >= zlo) & (xyz[idx, 2] <= zhi) & (label[idx] == 0)]
        q = xyz[idx] - c
        d = np.linalg.norm(q - np.outer(q @ a, a), axis=1)
        hit = idx[d <= radius + radius_tolerance_m]
        label[hit] = 1
        inst[hit] = stem
        added += int(hit.size)
    log.info("stem completion: %d points added to %d stems", added, int(np.unique(inst[sel]).size))
    return label, inst, added


def _pieces(
    xyz: np.ndarray,
    inst: np.ndarray,
    sel: np.ndarray,
    height_m: np.ndarray | None,
    band_m: float | None,
) -> np.ndarray:
    """The piece (0..P-1) of each stem point ``sel``: its stem and, with ``band_m``, its
    band of height above ground (else above the lowest stem point), numbered in the order
    of (stem, band)."""
    key = inst[sel].astype(np.int64)
    if band_m is not None:
        base = xyz[sel, 2]
        base -= np.nanmin(base)
        if height_m is not None:
            hs = np.asarray(height_m[sel], dtype=np.float64)  # the stem points' alone
            base = np.where(np.isfinite(hs), hs, base)
            del hs
        key *= 100_000
        key += np.floor(np.maximum(base, 0.0) / band_m).astype(np.int64)
    return unique_inverse(key)[1]


def _free_points(
    xyz: np.ndarray,
    label: np.ndarray,
    finite: np.ndarray | None,
    ground: np.ndarray | None,
    height_m: np.ndarray | None,
    foot_min_height_m: float | None,
) -> np.ndarray:
    """``(N,)`` bool: the points the completion may label (valid, not stem, not ground
    unless a foot's, see :func:`complete_stems`), in blocks (no other whole-cloud
    temporaries)."""
    free = np.empty(label.size, dtype=bool)
    foot = None if foot_min_height_m is None or height_m is None else float(foot_min_height_m)
    with np.errstate(invalid="ignore"):
        for s in range(0, free.size, _BLOCK):
            part = label[s : s + _BLOCK] == 0
            part &= finite_rows(xyz[s : s + _BLOCK]) if finite is None else finite[s : s + _BLOCK]
            if ground is not None:
                off = ~np.asarray(ground[s : s + _BLOCK], dtype=bool)
                if foot is not None:
                    # The ground filter's threshold (0.3 m for CSF) takes the foot of every
                    # stem: inside a kept stem's cylinder, ground points above the cloth join
                    # the stem (compared in float64).
                    off |= np.asarray(height_m[s : s + _BLOCK], dtype=np.float64) >= foot  # type: ignore[index]
                part &= off
            free[s : s + _BLOCK] = part
    return free


class _DiskGrid:
    """The candidate points within a horizontal distance of each of K centres, by a grid.

    The candidates are the points ``free`` flags (an ``(N,)`` mask). Only the cells that
    some disk's bounding box overlaps are indexed: the candidates' cells are computed (two
    floors per point, in each of two passes), those in a needed cell are sorted by cell,
    and each disk reads its cells' runs and keeps the points within its radius
    (``dx*dx + dy*dy <= r*r``, the same set a KD-tree's ball query gives)."""

    _MAX_CELLS = 1 << 22

    def __init__(
        self, xyz: np.ndarray, free: np.ndarray, centre: np.ndarray, reach: np.ndarray
    ) -> None:
        self.xyz, self.centre, self.reach = xyz, centre.reshape(-1, 2), reach
        dtype = np.int32 if xyz.shape[0] < 2**31 else np.int64
        if reach.size == 0:
            self.sub = np.empty(0, dtype=dtype)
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
            lambda: self._needed(xyz, free, need, nx, ny), nx * ny, dtype
        )

    def _needed(
        self, xyz: np.ndarray, free: np.ndarray, need: np.ndarray, nx: int, ny: int
    ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Per block of the cloud: its candidates (``free``) in a needed cell and their
        cells (blocks computed on the kernels' threads, yielded in order)."""
        lo, g = self.lo, self.g

        def one(s: int) -> tuple[np.ndarray, np.ndarray]:
            c = s + np.flatnonzero(free[s : s + _BLOCK])
            ix = np.floor((xyz[c, 0] - lo[0]) / g)
            iy = np.floor((xyz[c, 1] - lo[1]) / g)
            inside = (ix >= 0) & (ix < nx) & (iy >= 0) & (iy < ny)
            k = np.where(inside, ix * ny + iy, 0).astype(np.int32)  # at most 4 M cells
            keep = inside & need[k]
            return c[keep], k[keep]

        yield from in_threads(one, range(0, free.size, _BLOCK), kernels.get_num_threads())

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
