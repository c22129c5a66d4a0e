"""Grouping stem points into stems: voxel-linked clusters, their height and their base.

Used by the evaluation (predicted instances and, without ``tree_id``, the ground-truth
trees) and by the 3D refinement (:mod:`cubeseg.pointcloud.refine`).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from cubeseg.errors import ConfigError
from cubeseg.pointcloud.arrays import cell_range, unique_inverse

__all__ = ["STEM_BASE_HEIGHT_M", "base_distance", "cluster_points", "drop_short_instances"]

#: Points per block where a pass over the points needs temporaries (bounds their memory).
_BLOCK = 1 << 20
#: Height above a tree's lowest stem point within which its stem points give its base.
STEM_BASE_HEIGHT_M: float = 0.5


def cluster_points(
    xyz: np.ndarray, cluster_distance_m: float, min_cluster_points: int = 1
) -> np.ndarray:
    """Group points into connected clusters on a voxel grid.

    Points are binned into cubic voxels of side ``cluster_distance_m``; occupied
    voxels that touch (26-neighbourhood: faces, edges or corners) belong to the
    same cluster.  Hence two points closer than ``cluster_distance_m`` in every
    axis are always in the same cluster, and points up to ``2 sqrt(3)`` times
    that distance apart may be linked.  Clusters with fewer than
    ``min_cluster_points`` points are dropped.

    Parameters
    ----------
    xyz
        (N, 3) float coordinates in metres.
    cluster_distance_m
        Voxel side (linking distance) in metres, > 0.
    min_cluster_points
        Smallest kept cluster, in points.

    Returns
    -------
    numpy.ndarray
        (N,) int64 cluster number, 0..K-1 for kept clusters (numbered in the
        order of their lowest voxel key, so deterministic), -1 for points of
        dropped clusters.

    Notes
    -----
    Memory is about 35 bytes per point at the peak (voxel keys, their sorted
    copy, the inverse; traced on the 2.9 M stem points of a fused plot, was 49
    with ``np.unique``'s inverse) plus 13 candidate edges per occupied voxel; a
    few million points take a hundred MB and a second.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must have shape (N, 3), got {xyz.shape}")
    if not cluster_distance_m > 0:
        raise ConfigError(
            f"evaluation.cluster_distance_m must be > 0 m, got {cluster_distance_m!r}"
        )
    n = len(xyz)
    if n == 0:
        return np.empty(0, dtype=np.int64)
    if not np.isfinite(xyz).all():
        raise ValueError("xyz holds non-finite coordinates; drop them before clustering")
    key, dims = _voxel_keys(xyz, cluster_distance_m)
    ukeys, inverse = unique_inverse(key)
    del key
    m = len(ukeys)
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                # the 13 offsets of one half of the 26-neighbourhood
                if (dx, dy, dz) <= (0, 0, 0):
                    continue
                offset = (dx * dims[1] + dy) * dims[2] + dz
                target = ukeys + offset
                pos = np.searchsorted(ukeys, target)
                pos[pos >= m] = m - 1
                hit = ukeys[pos] == target
                if hit.any():
                    rows.append(np.flatnonzero(hit))
                    cols.append(pos[hit])
    if rows:
        r = np.concatenate(rows)
        c = np.concatenate(cols)
    else:
        r = c = np.empty(0, dtype=np.int64)
    graph = coo_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(m, m))
    _, voxel_comp = connected_components(graph, directed=False)
    point_comp = voxel_comp[inverse]
    counts = np.bincount(point_comp)
    kept = counts >= min_cluster_points
    relabel = np.full(len(counts), -1, dtype=np.int64)
    relabel[kept] = np.arange(int(kept.sum()), dtype=np.int64)
    return relabel[point_comp]


def _voxel_keys(xyz: np.ndarray, cluster_distance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Each point's voxel as one int64 (x major) and the voxel grid's ``dims``, with one
    empty voxel of padding on each side so that key + offset never wraps; in blocks (no
    ``(N, 3)`` temporaries)."""
    lo, hi = cell_range(xyz, cluster_distance_m)  # type: ignore[misc]  # len(xyz) > 0
    lo = lo - 1
    dims = hi - lo + 2
    if float(dims[0]) * float(dims[1]) * float(dims[2]) >= 2.0**62:
        raise ConfigError(
            f"evaluation.cluster_distance_m = {cluster_distance_m} m is too small for the "
            f"extent of the stem points ({dims.tolist()} voxels); increase it."
        )
    key = np.empty(len(xyz), dtype=np.int64)
    for s in range(0, len(xyz), _BLOCK):
        vox = np.floor(xyz[s : s + _BLOCK] / cluster_distance_m).astype(np.int64) - lo
        key[s : s + _BLOCK] = (vox[:, 0] * dims[1] + vox[:, 1]) * dims[2] + vox[:, 2]
    return key, dims


def drop_short_instances(inst: np.ndarray, z: np.ndarray, min_height_m: float) -> np.ndarray:
    """Drop instances whose vertical extent is below ``min_height_m`` and renumber the rest.

    A stem is a vertical structure: a blob of stem-labelled points on the ground, a bush or a
    crown that spans less than ``min_height_m`` from its lowest to its highest point is not
    counted as a predicted tree. ``inst`` is the output of :func:`cluster_points` (-1 =
    dropped); the result keeps the order of the kept instances, numbered 0..K-1.
    """
    inst = np.asarray(inst, dtype=np.int64)
    if min_height_m <= 0 or len(inst) == 0 or inst.max() < 0:
        return inst
    k = int(inst.max()) + 1
    kept = inst >= 0
    zmin = np.full(k, np.inf)
    zmax = np.full(k, -np.inf)
    np.minimum.at(zmin, inst[kept], z[kept])
    np.maximum.at(zmax, inst[kept], z[kept])
    tall = (zmax - zmin) >= min_height_m
    renumber = np.where(tall, np.cumsum(tall) - 1, -1)
    out = np.full(len(inst), -1, dtype=np.int64)
    out[kept] = renumber[inst[kept]]
    return out


def base_distance(xyz: np.ndarray, group: np.ndarray, n: int) -> np.ndarray:
    """Horizontal distance from the scanner of each group's base (trees or instances).

    A base is the mean x, y of the group's points within ``STEM_BASE_HEIGHT_M`` of its
    lowest point; ``group`` holds ids ``0..n-1``, one per row of ``xyz``.
    """
    z = xyz[:, 2]
    zmin = np.full(n, np.inf)
    np.minimum.at(zmin, group, z)
    low = z <= zmin[group] + STEM_BASE_HEIGHT_M
    n_low = np.maximum(np.bincount(group[low], minlength=n), 1)
    bx = np.bincount(group[low], weights=xyz[low, 0], minlength=n) / n_low
    by = np.bincount(group[low], weights=xyz[low, 1], minlength=n) / n_low
    return np.hypot(bx, by)
