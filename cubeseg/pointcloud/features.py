"""Per-instance shape figures of grouped points (the refinement's and the completion's)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

__all__ = ["instance_features"]

#: Points per block where a whole-scan pass needs temporaries (bounds their memory).
_BLOCK = 1 << 20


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
