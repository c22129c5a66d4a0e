"""The evaluation's figures: tree counting (paper Table 1), image IoU and the metric columns.

Every IoU follows the one rule of :mod:`cubeseg.evaluation.iou` (NaN for an empty union).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import linear_sum_assignment

from cubeseg.evaluation.clustering import base_distance, cluster_points, drop_short_instances
from cubeseg.evaluation.iou import iou
from cubeseg.evaluation.points import ScanPoints

__all__ = ["NET", "count_trees", "f1", "image_iou", "ratio", "summarize"]

#: Prefix of the columns scoring the network's own labels (``stem_prob >= threshold``).
NET = "net_"


def ratio(num: float, den: float) -> float:
    """``num / den`` with 0/0 defined as 0 (precision, recall, F1)."""
    return float(num) / float(den) if den else 0.0


def f1(tp: float, fp: float, fn: float) -> float:
    """F1 = 2 tp / (2 tp + fp + fn) = harmonic mean of precision and recall; 0/0 -> 0."""
    return ratio(2 * tp, 2 * tp + fp + fn)


@dataclass(frozen=True)
class _Truth:
    """The ground-truth trees of one scan's kept points."""

    gt_idx: np.ndarray  # kept points that are stem points of a tree
    tree_of: np.ndarray  # tree (0..n_trees-1) of each gt_idx point
    tree_idx: np.ndarray  # (M,) tree of every kept point, -1 = none
    in_range: np.ndarray  # (n_trees,) bool: stem base within the detection range
    n_stem: np.ndarray  # (n_trees,) stem points per tree


def _truth_trees(
    pts: ScanPoints, *, detection_range_m: float, cluster_distance_m: float, min_cluster_points: int
) -> _Truth:
    """The ground-truth trees: ``tree_id`` or, without it, clusters of the gt stem points."""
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
    else:
        in_range = np.zeros(0, dtype=bool)
        n_stem = np.zeros(0)
    return _Truth(gt_idx, tree_of, tree_idx, in_range, n_stem)


def _instances(
    xyz: np.ndarray,
    ids: np.ndarray | None,
    *,
    cluster_distance_m: float,
    min_cluster_points: int,
    min_instance_height_m: float,
) -> np.ndarray:
    """Instance 0..K-1 (-1 none) of each predicted stem point: its ``ids`` or clusters."""
    if ids is not None:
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
        inst = cluster_points(xyz, cluster_distance_m, min_cluster_points)
    return drop_short_instances(inst, xyz[:, 2], min_instance_height_m)


def _score_labels(
    xyz: np.ndarray,
    truth: _Truth,
    pred: np.ndarray,
    instance: np.ndarray | None,
    *,
    cluster_distance_m: float,
    min_cluster_points: int,
    partial_fraction: float,
    fp_range_m: float,
    min_instance_height_m: float,
) -> dict[str, int]:
    """The counts of one labelling ``pred`` (kept points) against ``truth``."""
    in_range, tree_idx = truth.in_range, truth.tree_idx
    n_trees = len(in_range)
    n_hit = np.bincount(truth.tree_of, weights=pred[truth.gt_idx], minlength=n_trees)
    detected = in_range & (n_hit > 0)
    trees = int(in_range.sum())
    tp = int(detected.sum())
    partial = int((detected & (n_hit < partial_fraction * truth.n_stem)).sum())

    # predicted instances: the scan's own (stem_instance, the refinement's) or clusters
    pred_idx = np.flatnonzero(pred)
    inst = _instances(
        xyz[pred_idx],
        None if instance is None else instance[pred_idx],
        cluster_distance_m=cluster_distance_m,
        min_cluster_points=min_cluster_points,
        min_instance_height_m=min_instance_height_m,
    )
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
        candidate = base_distance(xyz[pred_idx[kept]], inst[kept], n_inst) <= fp_range_m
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
        "fp": fp,
        "fn": trees - tp,
        "partial": partial,
        "strict_tp": strict_tp,
        "strict_fp": strict_fp,
        "strict_fn": trees - strict_tp,
        "paper_fp": paper_fp,
        "instances": n_inst,
    }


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

    Parameters
    ----------
    pts
        The scan's kept points (:func:`read_stem_points`).
    detection_range_m, cluster_distance_m, min_cluster_points, partial_fraction
        See :func:`cubeseg.evaluation.evaluate.evaluate_scan`.
    fp_range_m
        Limits the FP candidates (``None``: ``detection_range_m``); ``paper_fp`` counts
        every instance overlapping no in-range tree, wherever it is.
    min_instance_height_m
        Shorter instances are dropped (0 keeps all).

    Returns
    -------
    dict
        ``trees, tp, fp, fn, partial, strict_tp, strict_fp, strict_fn, paper_fp,
        instances`` of the final labels (``pts.pred``, instances ``pts.instance`` when
        given, else clusters); when ``pts.net`` is not None also the same counts but
        ``trees`` of the network's labels, prefixed ``net_``: its instances are always
        clusters. The ground-truth trees are formed once for both.
    """
    if fp_range_m is None:
        fp_range_m = detection_range_m
    truth = _truth_trees(
        pts,
        detection_range_m=detection_range_m,
        cluster_distance_m=cluster_distance_m,
        min_cluster_points=min_cluster_points,
    )
    rules: dict[str, Any] = {
        "cluster_distance_m": cluster_distance_m,
        "min_cluster_points": min_cluster_points,
        "partial_fraction": partial_fraction,
        "fp_range_m": fp_range_m,
        "min_instance_height_m": min_instance_height_m,
    }
    counts = _score_labels(pts.xyz, truth, pts.pred, pts.instance, **rules)
    if pts.net is not None:
        net = _score_labels(pts.xyz, truth, pts.net, None, **rules)
        counts.update({f"{NET}{k}": v for k, v in net.items() if k != "trees"})
    return counts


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


def _ratios(counts: Mapping[str, Any], prefix: str) -> dict[str, float]:
    """The ratio columns of the counts named ``prefix + name``; all NaN when any is missing."""
    names = ("tp", "fp", "fn", "strict_tp", "strict_fp", "strict_fn", "paper_fp",
             "point_intersection", "point_union")  # fmt: skip
    values = [counts.get(prefix + k) for k in names]
    if any(v is None or (isinstance(v, float | np.floating) and math.isnan(v)) for v in values):
        return dict.fromkeys(
            (prefix + k for k in ("precision", "recall", "f1", "strict_f1", "point_iou",
                                  "paper_precision", "paper_f1")),
            math.nan,
        )  # fmt: skip
    tp, fp, fn, s_tp, s_fp, s_fn, paper_fp, inter, union = values
    return {
        f"{prefix}precision": ratio(tp, tp + fp),
        f"{prefix}recall": ratio(tp, tp + fn),
        f"{prefix}f1": f1(tp, fp, fn),
        f"{prefix}strict_f1": f1(s_tp, s_fp, s_fn),
        f"{prefix}point_iou": iou(inter, union),
        f"{prefix}paper_precision": ratio(tp, tp + paper_fp),
        f"{prefix}paper_f1": f1(tp, paper_fp, fn),
    }


def summarize(counts: Mapping[str, Any], image_ious: Iterable[float]) -> dict[str, Any]:
    """Compute the metric columns from raw counts and per-image IoUs.

    Parameters
    ----------
    counts
        Mapping with the count columns (``trees, tp, fp, fn, partial,
        strict_tp, strict_fp, strict_fn, paper_fp``) and ``point_intersection``,
        ``point_union``; optionally the same with the prefix ``net_`` (the network's
        own labels), NaN or absent when the scan has none.
    image_ious
        IoU of every image; NaN entries are ignored.

    Returns
    -------
    dict
        ``precision, recall, f1, strict_f1, image_iou_min, image_iou_mean,
        image_iou_max, point_iou, paper_precision, paper_f1`` (the last two from
        ``paper_fp``), and ``net_precision, net_recall, net_f1, net_strict_f1,
        net_point_iou, net_paper_precision, net_paper_f1`` by the same rules from the
        ``net_`` counts (all NaN when one of those is NaN or absent).  Ratios with a zero
        denominator are 0, except the IoUs, which are NaN when their union is empty.
    """
    lo, mean, hi = iou_stats(np.fromiter(image_ious, dtype=np.float64))
    out: dict[str, Any] = {"image_iou_min": lo, "image_iou_mean": mean, "image_iou_max": hi}
    out.update(_ratios(counts, ""))
    out.update(_ratios(counts, NET))
    return out
