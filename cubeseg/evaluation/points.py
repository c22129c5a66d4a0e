"""The points of a labelled LAZ that the evaluation needs: stem in the truth or a prediction.

The labelled LAZ itself (its dimensions, the writer) is owned by :mod:`cubeseg.io.lasout`;
this module streams one through it, counting every point in range and keeping only the
stem points. Two predictions are read: the final labels (``stem_label``, and the refined
``stem_instance`` ids when present) and, when the file has ``stem_prob``, the network's own
labels ``stem_prob >= threshold`` (NaN: not stem), before the ground rule and refinement.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import laspy
import numpy as np

from cubeseg.errors import ScanReadError
from cubeseg.io.lasout import labeled_dimensions, require_dimensions

__all__ = ["ScanPoints", "has_ground_truth", "read_stem_points"]

_REQUIRED_DIMS = ("gt_label", "stem_label")


def has_ground_truth(labeled_laz: str | os.PathLike[str]) -> bool:
    """Return whether a labelled scan carries ground truth (a ``gt_label`` dimension).

    Parameters
    ----------
    labeled_laz
        Labelled LAS/LAZ file (``results/labeled/{dataset}/{scan}.laz``).

    Returns
    -------
    bool
        True when the point format has a ``gt_label`` dimension.  ``tree_id``
        is optional: without it ground-truth trees are formed by clustering the
        ground-truth stem points (see :func:`evaluate_scan`).

    Notes
    -----
    Reads the header only.
    """
    return "gt_label" in labeled_dimensions(labeled_laz)


@dataclass
class ScanPoints:
    """Points of a labelled scan that are stem in the ground truth or a prediction.

    ``pred`` is the final labelling (``stem_label``), ``net`` the network's own
    (``stem_prob >= threshold``; None when the file has no ``stem_prob``). The in-range
    counts (``point_*``, ``*_points_in_range``) are over every point read, not only the
    kept ones; the ``net_`` ones are 0 when ``net`` is None.
    """

    xyz: np.ndarray  # (M, 3) float64, relative to the scanner
    gt: np.ndarray  # (M,) bool
    pred: np.ndarray  # (M,) bool
    tree_id: np.ndarray | None  # (M,) int64 or None
    n_points: int
    point_intersection: int
    point_union: int
    gt_points_in_range: int
    pred_points_in_range: int
    instance: np.ndarray | None = None  # (M,) int64 stem_instance (0 none) or None
    net: np.ndarray | None = None  # (M,) bool stem_prob >= threshold, or None
    net_point_intersection: int = 0
    net_point_union: int = 0
    net_pred_points_in_range: int = 0


def _in_range_counts(gt: np.ndarray, pred: np.ndarray, in_range: np.ndarray) -> np.ndarray:
    """``[|gt & pred|, |gt | pred|, |pred|]`` among the points ``in_range``, as int64."""
    g, p = gt & in_range, pred & in_range
    return np.array(
        [np.count_nonzero(g & p), np.count_nonzero(g | p), np.count_nonzero(p)], dtype=np.int64
    )


def read_stem_points(
    path: str | os.PathLike[str],
    *,
    detection_range_m: float,
    origin: Sequence[float],
    chunk_points: int,
    threshold: float = 0.5,
) -> ScanPoints:
    """Stream a labelled LAZ: count the stem points in range, keep those stem in any labelling.

    Parameters
    ----------
    path
        Labelled LAS/LAZ with ``gt_label`` and ``stem_label``; ``tree_id``,
        ``stem_instance`` and ``stem_prob`` are read when present.
    detection_range_m
        Horizontal distance from ``origin`` of the points counted in range.
    origin
        Scanner position in the file's coordinates; the kept ``xyz`` are relative to it.
    chunk_points
        Points decompressed at a time.
    threshold
        The network's labels are ``stem_prob >= threshold`` (NaN: not stem).

    Returns
    -------
    ScanPoints
        The points stem in the ground truth, the final labels or the network's labels,
        with the in-range counts of every point read.

    Notes
    -----
    One pass over the file; only x, y, z and the extra dimensions are decompressed. Memory:
    about 45 bytes per kept point plus one chunk's working arrays.
    """
    names = require_dimensions(path, _REQUIRED_DIMS)
    has_tree = "tree_id" in names
    has_inst = "stem_instance" in names
    has_prob = "stem_prob" in names
    sel = (
        laspy.DecompressionSelection.XY_RETURNS_CHANNEL
        | laspy.DecompressionSelection.Z
        | laspy.DecompressionSelection.ALL_EXTRA_BYTES
    )
    ox, oy, oz = (float(v) for v in origin)
    r2max = float(detection_range_m) ** 2
    parts: dict[str, list[np.ndarray]] = {
        "x": [], "y": [], "z": [], "gt": [], "pred": [], "net": [], "t": [], "i": []
    }  # fmt: skip
    n = gt_in = 0
    final_counts = np.zeros(3, dtype=np.int64)
    net_counts = np.zeros(3, dtype=np.int64)
    try:
        with laspy.open(path, decompression_selection=sel) as reader:
            for chunk in reader.chunk_iterator(chunk_points):
                x = np.asarray(chunk.x, dtype=np.float64) - ox
                y = np.asarray(chunk.y, dtype=np.float64) - oy
                gt = np.asarray(chunk["gt_label"]) == 1
                pred = np.asarray(chunk["stem_label"]) == 1
                inr = x * x + y * y <= r2max
                n += len(x)
                gt_in += int(np.count_nonzero(gt & inr))
                final_counts += _in_range_counts(gt, pred, inr)
                keep = gt | pred
                net = None
                if has_prob:
                    with np.errstate(invalid="ignore"):
                        net = np.asarray(chunk["stem_prob"]) >= threshold  # NaN -> False
                    net_counts += _in_range_counts(gt, net, inr)
                    keep |= net
                if not keep.any():
                    continue
                parts["x"].append(x[keep])
                parts["y"].append(y[keep])
                parts["z"].append(np.asarray(chunk.z, dtype=np.float64)[keep] - oz)
                parts["gt"].append(gt[keep])
                parts["pred"].append(pred[keep])
                if net is not None:
                    parts["net"].append(net[keep])
                if has_tree:
                    parts["t"].append(np.asarray(chunk["tree_id"]).astype(np.int64)[keep])
                if has_inst:
                    parts["i"].append(np.asarray(chunk["stem_instance"]).astype(np.int64)[keep])
    except (laspy.errors.LaspyException, ValueError, OSError) as exc:
        raise ScanReadError(
            f"{path}: reading the labelled scan failed ({exc}); the file may be truncated. "
            "Delete it and rerun the reproject rule."
        ) from exc

    def cat(key: str, dtype: Any) -> np.ndarray:
        return np.concatenate(parts[key]) if parts[key] else np.empty(0, dtype=dtype)

    xyz = np.column_stack([cat("x", np.float64), cat("y", np.float64), cat("z", np.float64)])
    inter, union, pred_in = (int(v) for v in final_counts)
    net_inter, net_union, net_in = (int(v) for v in net_counts)
    return ScanPoints(
        xyz=xyz,
        gt=cat("gt", bool),
        pred=cat("pred", bool),
        tree_id=cat("t", np.int64) if has_tree else None,
        n_points=n,
        point_intersection=inter,
        point_union=union,
        gt_points_in_range=gt_in,
        pred_points_in_range=pred_in,
        instance=cat("i", np.int64) if has_inst else None,
        net=cat("net", bool) if has_prob else None,
        net_point_intersection=net_inter,
        net_point_union=net_union,
        net_pred_points_in_range=net_in,
    )
