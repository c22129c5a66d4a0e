"""The evaluation's figures: tree counting (paper Table 1), image IoU and the metric columns.

Every IoU follows the one rule of :mod:`cubeseg.evaluation.iou` (NaN for an empty union).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from cubeseg.evaluation.clustering import base_distance, cluster_points, drop_short_instances
from cubeseg.evaluation.iou import iou
from cubeseg.evaluation.points import ScanPoints

__all__ = ["count_trees", "f1", "image_iou", "ratio", "summarize"]


def ratio(num: float, den: float) -> float:
    """``num / den`` with 0/0 defined as 0 (precision, recall, F1)."""
    return float(num) / float(den) if den else 0.0


def f1(tp: float, fp: float, fn: float) -> float:
    """F1 = 2 tp / (2 tp + fp + fn) = harmonic mean of precision and recall; 0/0 -> 0."""
    return ratio(2 * tp, 2 * tp + fp + fn)


def count_trees(
    pts: ScanPoints,
    *,
    detection_range_m: float,
    cluster_distance_m: float,
    min_cluster_points: int,
    partial_fraction: float,
    fp_range_m: float | None,
    min_instance_height_m: float = 0.0,
) -> dict[str, int]:
    """Paper counting and strict matching from the gt/pred stem points of one scan.

    ``fp_range_m`` limits the FP candidates (``None``: ``detection_range_m``);
    ``paper_fp`` counts every instance overlapping no in-range tree, wherever it is.
    """
    if fp_range_m is None:
        fp_range_m = detection_range_m
    m = len(pts.gt)
    # ground-truth tree of every kept point: index into the tree table, -1 = none
    gt_idx = np.flatnonzero(pts.gt)
    if pts.tree_id is not None:
        tid = pts.tree_id[gt_idx]
    else:
        tid = cluster_points(pts.xyz[gt_idx], cluster_distance_m, min_cluster_points) + 1
    has_tree = tid > 0
    gt_idx = gt_idx[has_tree]
    _, tree_of = np.unique(tid[has_tree], return_inverse=True)
    n_trees = int(tree_of.max()) + 1 if len(tree_of) else 0
    tree_idx = np.full(m, -1, dtype=np.int64)
    tree_idx[gt_idx] = tree_of

    if n_trees:
        in_range = base_distance(pts.xyz[gt_idx], tree_of, n_trees) <= detection_range_m
        n_stem = np.bincount(tree_of, minlength=n_trees)
        n_hit = np.bincount(tree_of, weights=pts.pred[gt_idx], minlength=n_trees)
    else:
        in_range = np.zeros(0, dtype=bool)
        n_stem = n_hit = np.zeros(0)
    detected = in_range & (n_hit > 0)
    trees = int(in_range.sum())
    tp = int(detected.sum())
    partial = int((detected & (n_hit < partial_fraction * n_stem)).sum())

    # predicted instances: the scan's own (stem_instance, the refinement's) or clusters
    pred_idx = np.flatnonzero(pts.pred)
    if pts.instance is not None:
        ids = pts.instance[pred_idx]
        _, inst = np.unique(ids, return_inverse=True)
        inst = inst.astype(np.int64) - (1 if (ids == 0).any() else 0)  # id 0 -> -1
        inst[ids == 0] = -1
        if inst.size and inst.max() >= 0:  # the same smallest instance as for clusters
            size = np.bincount(inst[inst >= 0])
            small = (inst >= 0) & (size[np.maximum(inst, 0)] < min_cluster_points)
            inst[small] = -1
            _, inst2 = np.unique(inst, return_inverse=True)
            inst = inst2.astype(np.int64) - (1 if (inst < 0).any() else 0)
    else:
        inst = cluster_points(pts.xyz[pred_idx], cluster_distance_m, min_cluster_points)
    inst = drop_short_instances(inst, pts.xyz[pred_idx, 2], min_instance_height_m)
    n_inst = int(inst.max()) + 1 if len(inst) and inst.max() >= 0 else 0
    t = tree_idx[pred_idx]
    ok = (inst >= 0) & (t >= 0)
    ok[ok] = in_range[t[ok]]
    overlapping = np.unique(inst[ok])
    # FP candidates: the instances whose base lies within fp_range_m (the paper: every
    # one). An instance's base is found like a tree's: the mean x, y of its points in
    # the lowest STEM_BASE_HEIGHT_M of the instance.
    candidate = np.ones(n_inst, dtype=bool)
    if n_inst:
        kept = inst >= 0
        candidate = base_distance(pts.xyz[pred_idx[kept]], inst[kept], n_inst) <= fp_range_m
    not_overlapping = np.ones(n_inst, dtype=bool)
    not_overlapping[overlapping] = False
    fp = int((candidate & not_overlapping).sum())
    paper_fp = int(not_overlapping.sum())

    # strict one-to-one matching, Hungarian on overlap counts (in-range trees x instances)
    matched = np.zeros(n_inst, dtype=bool)
    if len(overlapping):
        trees_in = np.flatnonzero(in_range)
        row_of = np.full(n_trees, -1, dtype=np.int64)
        row_of[trees_in] = np.arange(len(trees_in))
        col = np.searchsorted(overlapping, inst[ok])
        overlap = np.zeros((len(trees_in), len(overlapping)), dtype=np.int64)
        np.add.at(overlap, (row_of[t[ok]], col), 1)
        r, c = linear_sum_assignment(overlap, maximize=True)
        matched[overlapping[c[overlap[r, c] > 0]]] = True
    strict_tp = int(matched.sum())
    strict_fp = int((candidate & ~matched).sum())
    return {
        "trees": trees,
        "tp": tp,
        "fp": int(fp),
        "fn": trees - tp,
        "partial": partial,
        "strict_tp": strict_tp,
        "strict_fp": strict_fp,
        "strict_fn": trees - strict_tp,
        "paper_fp": paper_fp,
        "instances": n_inst,
    }


def image_iou(
    prob: np.ndarray,
    gt_mask: np.ndarray,
    point_index: np.ndarray | None = None,
    *,
    threshold: float = 0.5,
) -> tuple[float, int, int, int]:
    """IoU of stem pixels of one face image.

    Parameters
    ----------
    prob
        (S, S) float stem probability; NaN (empty pixel) counts as background.
    gt_mask
        (S, S) ground-truth mask, 1 = stem.
    point_index
        Optional (S, S) winning point per pixel; pixels with -1 (empty) are
        background in the prediction whatever ``prob`` holds.
    threshold
        A pixel is predicted stem when ``prob >= threshold``.

    Returns
    -------
    (iou, intersection, union, gt_pixels)
        Pixel counts; ``iou`` is NaN when neither the prediction nor the
        ground truth has a stem pixel.
    """
    with np.errstate(invalid="ignore"):
        pred = np.asarray(prob) >= threshold
    if point_index is not None:
        pred &= np.asarray(point_index) >= 0
    gt = np.asarray(gt_mask) == 1
    if pred.shape != gt.shape:
        raise ValueError(f"prob {pred.shape} and gt_mask {gt.shape} differ in shape")
    inter = int(np.count_nonzero(pred & gt))
    union = int(np.count_nonzero(pred | gt))
    return iou(inter, union), inter, union, int(np.count_nonzero(gt))


def iou_stats(ious: Iterable[float] | np.ndarray) -> tuple[float, float, float]:
    vals = np.asarray(ious, dtype=np.float64)
    vals = vals[np.isfinite(vals)]
    if not len(vals):
        return math.nan, math.nan, math.nan
    return float(vals.min()), float(vals.mean()), float(vals.max())


def summarize(counts: Mapping[str, Any], image_ious: Iterable[float]) -> dict[str, Any]:
    """Compute the metric columns from raw counts and per-image IoUs.

    Parameters
    ----------
    counts
        Mapping with the count columns (``trees, tp, fp, fn, partial,
        strict_tp, strict_fp, strict_fn``) and ``point_intersection``,
        ``point_union``.
    image_ious
        IoU of every image; NaN entries are ignored.

    Returns
    -------
    dict
        ``precision, recall, f1, strict_f1, image_iou_min, image_iou_mean,
        image_iou_max, point_iou, paper_precision, paper_f1`` (the last two from
        ``paper_fp``).  Ratios with a zero denominator are 0, except the IoUs, which
        are NaN when their union is empty.
    """
    tp, fp, fn = counts["tp"], counts["fp"], counts["fn"]
    paper_fp = counts["paper_fp"]
    lo, mean, hi = iou_stats(np.fromiter(image_ious, dtype=np.float64))
    return {
        "precision": ratio(tp, tp + fp),
        "recall": ratio(tp, tp + fn),
        "f1": f1(tp, fp, fn),
        "strict_f1": f1(counts["strict_tp"], counts["strict_fp"], counts["strict_fn"]),
        "image_iou_min": lo,
        "image_iou_mean": mean,
        "image_iou_max": hi,
        "point_iou": iou(counts["point_intersection"], counts["point_union"]),
        "paper_precision": ratio(tp, tp + paper_fp),
        "paper_f1": f1(tp, paper_fp, fn),
    }
