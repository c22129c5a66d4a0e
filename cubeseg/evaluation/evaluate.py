"""Evaluation of labelled scans against their ground truth (paper section 3).

Two families of figures are computed for every (dataset, scan) pair:

* **Stem detection** (paper Table 1): ground-truth trees within
  ``detection_range_m`` of the scanner are counted as true positives (TP) when
  at least one of their stem points is labelled stem, false negatives (FN)
  otherwise; predicted stem instances (stem-labelled points grouped into trees)
  that overlap no in-range ground-truth tree are false positives (FP).  A TP
  with less than ``partial_fraction`` of its stem points labelled is *partial*.
  A strict one-to-one variant matches instances and trees by overlap
  (``strict_*`` columns), which penalises one instance spanning two trees.
* **Segmentation quality** (paper Table 2): IoU of stem pixels of every face
  image (view x face) and the IoU of stem points in 3D within the detection
  range.

The exact rules are in ``docs/evaluation.md``; the functions here are what the
workflow's ``evaluate`` rule calls through :func:`evaluate_all`.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import laspy
import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from cubeseg.errors import ConfigError, FormatError, ScanReadError
from cubeseg.io.files import atomic_output
from cubeseg.io.stores import invalid, open_faces, open_predictions

__all__ = [
    "METRICS_COLUMNS",
    "IMAGE_IOU_COLUMNS",
    "STEM_BASE_HEIGHT_M",
    "cluster_points",
    "has_ground_truth",
    "image_iou",
    "evaluate_scan",
    "summarize",
    "write_tables",
    "make_entries",
    "evaluate_all",
]

log = logging.getLogger(__name__)

#: Columns of ``results/metrics.csv``, in order.
METRICS_COLUMNS: list[str] = [
    "dataset",
    "scan",
    "trees",
    "tp",
    "fp",
    "fn",
    "partial",
    "precision",
    "recall",
    "f1",
    "strict_tp",
    "strict_fp",
    "strict_fn",
    "strict_f1",
    "image_iou_min",
    "image_iou_mean",
    "image_iou_max",
    "point_iou",
    "paper_fp",
    "paper_precision",
    "paper_f1",
]

#: Columns of ``results/image_iou.csv``, in order.
IMAGE_IOU_COLUMNS: list[str] = ["dataset", "scan", "view", "face", "iou"]

#: Height above a tree's lowest stem point within which its stem points give its base.
STEM_BASE_HEIGHT_M: float = 0.5

#: Raw sums carried in a per-scan row so that per-dataset rows can be aggregated.
_COUNT_COLUMNS = [
    "trees",
    "tp",
    "fp",
    "fn",
    "partial",
    "strict_tp",
    "strict_fp",
    "strict_fn",
    "paper_fp",
]
_RAW_COLUMNS = [
    "point_intersection",
    "point_union",
    "gt_points_in_range",
    "pred_points_in_range",
    "instances",
    "n_points",
    "gt_stem_images",
]

_REQUIRED_DIMS = ("gt_label", "stem_label")
_DEFAULT_CHUNK_POINTS = 2_000_000
_ALL = "all"


# --------------------------------------------------------------------------- helpers


def _ratio(num: float, den: float) -> float:
    """``num / den`` with 0/0 defined as 0 (precision, recall, F1)."""
    return float(num) / float(den) if den else 0.0


def _iou(intersection: float, union: float) -> float:
    """``intersection / union``; NaN when the union is empty (no stem in either)."""
    return float(intersection) / float(union) if union else math.nan


def _f1(tp: float, fp: float, fn: float) -> float:
    """F1 = 2 tp / (2 tp + fp + fn) = harmonic mean of precision and recall; 0/0 -> 0."""
    return _ratio(2 * tp, 2 * tp + fp + fn)


def _dim_names(path: str | os.PathLike[str]) -> set[str]:
    try:
        with laspy.open(path) as reader:
            return set(reader.header.point_format.dimension_names)
    except FileNotFoundError as exc:
        raise ScanReadError(
            f"{path}: labelled scan not found; expected the LAZ written by the reproject rule "
            "(results/labeled/{dataset}/{scan}.laz). Run the workflow up to reproject first."
        ) from exc
    except (laspy.errors.LaspyException, ValueError) as exc:
        raise ScanReadError(
            f"{path}: cannot read the labelled scan ({exc}); expected a LAS/LAZ file. "
            "Delete it and rerun the reproject rule."
        ) from exc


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
    return "gt_label" in _dim_names(labeled_laz)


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
    Memory is about 60 bytes per point (voxel keys, their sort and inverse)
    plus 13 candidate edges per occupied voxel; a few million points take a
    few hundred MB and seconds.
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
    vox = np.floor(xyz / cluster_distance_m).astype(np.int64)
    # one empty voxel of padding on each side, so that key + offset never wraps
    vox -= vox.min(axis=0) - 1
    dims = vox.max(axis=0) + 2
    if float(dims[0]) * float(dims[1]) * float(dims[2]) >= 2.0**62:
        raise ConfigError(
            f"evaluation.cluster_distance_m = {cluster_distance_m} m is too small for the "
            f"extent of the stem points ({dims.tolist()} voxels); increase it."
        )
    key = (vox[:, 0] * dims[1] + vox[:, 1]) * dims[2] + vox[:, 2]
    del vox
    ukeys, inverse = np.unique(key, return_inverse=True)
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


@dataclass
class _ScanPoints:
    """Points of a labelled scan that are stem in the ground truth or the prediction."""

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


def _read_labeled(
    path: str | os.PathLike[str],
    *,
    detection_range_m: float,
    origin: Sequence[float],
    chunk_points: int,
) -> _ScanPoints:
    names = _dim_names(path)
    missing = [d for d in _REQUIRED_DIMS if d not in names]
    if missing:
        raise FormatError(
            f"{path}: labelled scan lacks dimension(s) {missing}; expected the extra dimensions "
            "gt_label (ground truth) and stem_label (prediction). Check that the scan has ground "
            "truth (has_ground_truth) and that the file was written by the reproject rule."
        )
    has_tree = "tree_id" in names
    has_inst = "stem_instance" in names
    sel = (
        laspy.DecompressionSelection.XY_RETURNS_CHANNEL
        | laspy.DecompressionSelection.Z
        | laspy.DecompressionSelection.ALL_EXTRA_BYTES
    )
    ox, oy, oz = (float(v) for v in origin)
    r2max = float(detection_range_m) ** 2
    parts: dict[str, list[np.ndarray]] = {
        "x": [], "y": [], "z": [], "gt": [], "pred": [], "t": [], "i": []
    }  # fmt: skip
    n = inter = union = gt_in = pred_in = 0
    try:
        with laspy.open(path, decompression_selection=sel) as reader:
            for chunk in reader.chunk_iterator(chunk_points):
                x = np.asarray(chunk.x, dtype=np.float64) - ox
                y = np.asarray(chunk.y, dtype=np.float64) - oy
                gt = np.asarray(chunk["gt_label"]) == 1
                pred = np.asarray(chunk["stem_label"]) == 1
                inr = x * x + y * y <= r2max
                n += len(x)
                inter += int(np.count_nonzero(gt & pred & inr))
                union += int(np.count_nonzero((gt | pred) & inr))
                gt_in += int(np.count_nonzero(gt & inr))
                pred_in += int(np.count_nonzero(pred & inr))
                keep = gt | pred
                if not keep.any():
                    continue
                parts["x"].append(x[keep])
                parts["y"].append(y[keep])
                parts["z"].append(np.asarray(chunk.z, dtype=np.float64)[keep] - oz)
                parts["gt"].append(gt[keep])
                parts["pred"].append(pred[keep])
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
    return _ScanPoints(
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
    )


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


def _base_distance(xyz: np.ndarray, group: np.ndarray, n: int) -> np.ndarray:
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


def _count_trees(
    pts: _ScanPoints,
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
        in_range = _base_distance(pts.xyz[gt_idx], tree_of, n_trees) <= detection_range_m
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
        candidate = _base_distance(pts.xyz[pred_idx[kept]], inst[kept], n_inst) <= fp_range_m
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
    return _iou(inter, union), inter, union, int(np.count_nonzero(gt))


def _image_table(
    faces_zarr: str | os.PathLike[str],
    predictions_zarr: str | os.PathLike[str],
    *,
    dataset: str,
    scan: str,
    threshold: float,
) -> pd.DataFrame:
    faces = open_faces(faces_zarr, ("point_index",))
    if "gt_mask" not in faces:
        raise invalid(
            "faces", faces_zarr,
            "array 'gt_mask' missing: the scan was projected without gt_label, so there is "
            "no ground truth to score against",
        )  # fmt: skip
    preds = open_predictions(predictions_zarr, faces, faces_zarr, attributes=False)
    gt_mask, point_index, prob = faces["gt_mask"], faces["point_index"], preds["prob"]
    n_views, n_faces = prob.shape[:2]
    names = list(faces.attrs.get("faces", [f"face{i}" for i in range(n_faces)]))
    records = []
    for v in range(n_views):
        for f in range(n_faces):
            iou, inter, union, gt_pixels = image_iou(
                prob[v, f], gt_mask[v, f], point_index[v, f], threshold=threshold
            )
            records.append((dataset, scan, v, names[f], iou, inter, union, gt_pixels))
    return pd.DataFrame.from_records(
        records, columns=[*IMAGE_IOU_COLUMNS, "intersection", "union", "gt_pixels"]
    ).astype(
        {
            "view": "int64",
            "iou": "float64",
            "intersection": "int64",
            "union": "int64",
            "gt_pixels": "int64",
        }
    )


def _empty_image_table() -> pd.DataFrame:
    """The image table of a scan without face predictions: no rows."""
    columns = [*IMAGE_IOU_COLUMNS, "intersection", "union", "gt_pixels"]
    return pd.DataFrame({c: pd.Series(dtype="object") for c in columns}).astype(
        {"view": "int64", "iou": "float64", "intersection": "int64", "union": "int64",
         "gt_pixels": "int64"}
    )  # fmt: skip


def _iou_stats(ious: pd.Series | np.ndarray) -> tuple[float, float, float]:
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
    lo, mean, hi = _iou_stats(np.fromiter(image_ious, dtype=np.float64))
    return {
        "precision": _ratio(tp, tp + fp),
        "recall": _ratio(tp, tp + fn),
        "f1": _f1(tp, fp, fn),
        "strict_f1": _f1(counts["strict_tp"], counts["strict_fp"], counts["strict_fn"]),
        "image_iou_min": lo,
        "image_iou_mean": mean,
        "image_iou_max": hi,
        "point_iou": _iou(counts["point_intersection"], counts["point_union"]),
        "paper_precision": _ratio(tp, tp + paper_fp),
        "paper_f1": _f1(tp, paper_fp, fn),
    }


def evaluate_scan(
    labeled_laz: str | os.PathLike[str],
    faces_zarr: str | os.PathLike[str] | None,
    predictions_zarr: str | os.PathLike[str] | None,
    *,
    dataset: str,
    scan: str,
    threshold: float = 0.5,
    detection_range_m: float = 15.0,
    cluster_distance_m: float = 0.3,
    min_cluster_points: int = 10,
    partial_fraction: float = 0.6,
    fp_range_m: float | None = None,
    min_instance_height_m: float = 1.0,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    chunk_points: int = _DEFAULT_CHUNK_POINTS,
) -> tuple[dict[str, Any], pd.DataFrame]:
    """Evaluate one labelled scan against its ground truth.

    Parameters
    ----------
    labeled_laz
        Labelled LAS/LAZ with dimensions ``gt_label`` and ``stem_label`` (and
        ``tree_id`` for synthetic scans); only x, y, z and the extra
        dimensions are decompressed, in chunks of ``chunk_points``.
    faces_zarr
        Faces store of the scan (``gt_mask``, ``point_index``, attribute ``faces``);
        not read (may be None) when ``predictions_zarr`` is None.
    predictions_zarr
        Predictions store (``prob``) of the dataset's model for that scan, or None for
        a labelled scan without face predictions (a peer such as 3DFin): then there is
        no image table and the image IoU columns are NaN.
    dataset, scan
        Names written into the row and the image table.
    threshold
        Stem probability threshold of the face images (``reprojection.threshold``).
    detection_range_m
        Horizontal distance from the scanner of evaluated tree bases and points.
    cluster_distance_m, min_cluster_points
        Voxel linking distance and smallest kept instance of predicted stem
        instances (see :func:`cluster_points`).
    partial_fraction
        A TP with less than this share of its ground-truth stem points labelled
        stem is counted as partial.
    min_instance_height_m
        Predicted instances spanning less than this vertically are dropped
        (see :func:`drop_short_instances`); 0 keeps every instance.
    fp_range_m
        Only instances overlapping no in-range tree that have a point within this
        horizontal distance of the scanner are FPs, in both countings; ``None``: the
        detection range (trees beyond it are not scored, so finding them is no
        error). The paper's literal rule (every such instance, wherever it is)
        is always reported as ``paper_fp``, ``paper_precision``, ``paper_f1``.
    origin
        Scanner position in the file's coordinates (0, 0, 0 for scanner-centred
        scans such as the synthetic ones); ranges are measured from its x, y.
    chunk_points
        Points decompressed at a time.

    Returns
    -------
    (row, image_iou)
        ``row``: dict with every column of :data:`METRICS_COLUMNS` plus raw
        sums (``point_intersection``, ``point_union``, ``gt_points_in_range``,
        ``pred_points_in_range``, ``instances``, ``n_points``,
        ``gt_stem_images``) used to aggregate scans.  ``image_iou``: one row
        per (view, face) with the columns of :data:`IMAGE_IOU_COLUMNS` plus
        the ``intersection``, ``union`` and ``gt_pixels`` pixel counts.

    Notes
    -----
    Memory: the points that are stem in the ground truth or the prediction are
    kept (about 40 bytes each, plus about 60 bytes each while clustering);
    every other point is only counted, one chunk of ``chunk_points`` (about
    30 bytes per point of working arrays) at a time.  The face images are read
    one (view, face) at a time.
    """
    if not detection_range_m > 0:
        raise ConfigError(f"evaluation.detection_range_m must be > 0, got {detection_range_m!r}")
    if not 0 <= partial_fraction <= 1:
        raise ConfigError(
            f"evaluation.partial_fraction must be in [0, 1], got {partial_fraction!r}"
        )
    if fp_range_m is not None and not fp_range_m > 0:
        raise ConfigError(
            f"evaluation.fp_range_m must be > 0, or null for the detection range; got "
            f"{fp_range_m!r}"
        )
    if not min_instance_height_m >= 0:
        raise ConfigError(
            f"evaluation.min_instance_height_m must be >= 0, got {min_instance_height_m!r}"
        )
    if int(min_cluster_points) < 1:
        raise ConfigError(f"evaluation.min_cluster_points must be >= 1, got {min_cluster_points!r}")
    pts = _read_labeled(
        labeled_laz,
        detection_range_m=detection_range_m,
        origin=origin,
        chunk_points=int(chunk_points),
    )
    counts = _count_trees(
        pts,
        detection_range_m=detection_range_m,
        cluster_distance_m=cluster_distance_m,
        min_cluster_points=int(min_cluster_points),
        partial_fraction=partial_fraction,
        fp_range_m=fp_range_m,
        min_instance_height_m=float(min_instance_height_m),
    )
    if predictions_zarr is None:
        images = _empty_image_table()
    else:
        if faces_zarr is None:
            raise ConfigError(
                f"evaluate: {dataset}/{scan} has a predictions store ({predictions_zarr}) but "
                "no faces store; the image IoU needs both (pass the scan's faces Zarr)."
            )
        images = _image_table(
            faces_zarr, predictions_zarr, dataset=dataset, scan=scan, threshold=threshold
        )
    row: dict[str, Any] = {"dataset": dataset, "scan": scan}
    row.update(counts)
    row.update(
        point_intersection=pts.point_intersection,
        point_union=pts.point_union,
        gt_points_in_range=pts.gt_points_in_range,
        pred_points_in_range=pts.pred_points_in_range,
        n_points=pts.n_points,
        gt_stem_images=int((images["gt_pixels"] > 0).sum()),
    )
    row.update(summarize(row, images["iou"]))
    log.info(
        "%s/%s: %d trees in range, TP %d, FP %d, FN %d, partial %d, strict TP %d; "
        "F1 %.3f, point IoU %.3f, mean image IoU %.3f",
        dataset,
        scan,
        row["trees"],
        row["tp"],
        row["fp"],
        row["fn"],
        row["partial"],
        row["strict_tp"],
        row["f1"],
        row["point_iou"],
        row["image_iou_mean"],
    )
    return row, images


def _tables(
    per_scan_results: Iterable[tuple[Mapping[str, Any], pd.DataFrame]],
) -> tuple[pd.DataFrame, pd.DataFrame]:
    results = list(per_scan_results)
    for row, _ in results:
        if row["scan"] == _ALL:
            raise ConfigError(
                f"scan name '{_ALL}' (dataset {row['dataset']}) is reserved for the per-dataset "
                "rows of metrics.csv; rename the scan in the config."
            )
    frames = [df for _, df in results if len(df)]
    images = (
        pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=IMAGE_IOU_COLUMNS)
    )
    rows: list[dict[str, Any]] = []
    datasets = list(dict.fromkeys(str(row["dataset"]) for row, _ in results))
    for ds in datasets:
        scan_rows = sorted(
            (dict(r) for r, _ in results if str(r["dataset"]) == ds), key=lambda r: str(r["scan"])
        )
        rows.extend(scan_rows)
        total: dict[str, Any] = {"dataset": ds, "scan": _ALL}
        for col in _COUNT_COLUMNS + _RAW_COLUMNS:
            total[col] = int(sum(int(r.get(col, 0)) for r in scan_rows))
        total.update(summarize(total, images.loc[images["dataset"] == ds, "iou"]))
        rows.append(total)
    metrics = pd.DataFrame.from_records(rows, columns=METRICS_COLUMNS + _RAW_COLUMNS)
    return metrics, images


def write_tables(
    per_scan_results: Iterable[tuple[Mapping[str, Any], pd.DataFrame]],
    metrics_csv: str | os.PathLike[str],
    image_iou_csv: str | os.PathLike[str],
) -> pd.DataFrame:
    """Write ``metrics.csv`` and ``image_iou.csv`` from per-scan results.

    Parameters
    ----------
    per_scan_results
        ``(row, image_iou)`` pairs as returned by :func:`evaluate_scan`.
    metrics_csv
        Output: one row per (dataset, scan), scans sorted by name, followed by
        one row per dataset with scan ``all``: counts summed over its scans,
        precision/recall/F1 recomputed from the sums, image IoU min/mean/max
        over all its images, point IoU from the summed intersections and
        unions.  Columns exactly :data:`METRICS_COLUMNS`.
    image_iou_csv
        Output: columns :data:`IMAGE_IOU_COLUMNS`, one row per image.

    Returns
    -------
    pandas.DataFrame
        The metrics table, with the raw sums as extra columns (not written).

    Notes
    -----
    Both files are written atomically; memory is that of the tables.
    """
    metrics, images = _tables(per_scan_results)
    with atomic_output(metrics_csv) as tmp:
        metrics[METRICS_COLUMNS].to_csv(tmp, index=False)
    with atomic_output(image_iou_csv) as tmp:
        images[IMAGE_IOU_COLUMNS].to_csv(tmp, index=False)
    log.info(
        "wrote %s (%d rows) and %s (%d rows)", metrics_csv, len(metrics), image_iou_csv, len(images)
    )
    return metrics


def make_entries(
    datasets: Sequence[str],
    scans: Sequence[str],
    labeled: Sequence[str | os.PathLike[str]],
    faces: Sequence[str | os.PathLike[str]],
    predictions: Sequence[str | os.PathLike[str]],
    origins: Sequence[Sequence[float]] | None = None,
    with_images: Sequence[bool] | None = None,
) -> list[dict[str, Any]]:
    """Zip parallel lists (as a Snakemake rule has them) into entries for :func:`evaluate_all`.

    ``origins`` (optional) gives each scan's scanner position in its file's
    coordinates (the config's ``origin`` of path scans; 0, 0, 0 otherwise).
    ``with_images`` (optional, one flag per item of ``datasets``) marks the items that
    have face predictions; ``faces`` and ``predictions`` then list those items only, in
    order, and the others get ``faces = predictions = None`` (no image IoU: a peer such
    as 3DFin). Without it every item has both.
    """
    if with_images is not None:
        flags = [bool(f) for f in with_images]
        n_img = sum(flags)
        if len(flags) != len(datasets) or len(faces) != n_img or len(predictions) != n_img:
            raise ConfigError(
                f"evaluate: with_images has {len(flags)} flags ({n_img} true) for "
                f"{len(datasets)} items, but faces and predictions have {len(faces)} and "
                f"{len(predictions)} items; expected one flag per item and one faces and "
                "predictions store per true flag. Fix the evaluate rule's lists."
            )
        it_f, it_p = iter(faces), iter(predictions)
        faces = [next(it_f) if f else None for f in flags]
        predictions = [next(it_p) if f else None for f in flags]
    lists = [datasets, scans, labeled, faces, predictions]
    if origins is not None:
        lists.append(origins)
    if len({len(x) for x in lists}) != 1:
        raise ConfigError(
            "evaluate: datasets, scans, labeled, faces, predictions (and origins) must be lists "
            f"of equal length, got {[len(x) for x in lists]}; fix the evaluate rule's expand() "
            "calls."
        )
    entries = [
        {"dataset": d, "scan": s, "labeled": lab, "faces": f, "predictions": p}
        for d, s, lab, f, p in zip(datasets, scans, labeled, faces, predictions, strict=True)
    ]
    if origins is not None:
        for entry, origin in zip(entries, origins, strict=True):
            entry["origin"] = tuple(float(v) for v in origin)
    return entries


_ENTRY_KEYS = ("dataset", "scan", "labeled", "faces", "predictions")
_ENTRY_OPTIONAL = ("origin",)


def evaluate_all(
    entries: Iterable[Mapping[str, Any]],
    metrics_csv: str | os.PathLike[str],
    image_iou_csv: str | os.PathLike[str],
    **settings: Any,
) -> pd.DataFrame:
    """Evaluate every (dataset, scan) entry and write the two tables.

    Parameters
    ----------
    entries
        Dicts with ``dataset``, ``scan``, ``labeled`` (labelled LAZ),
        ``faces`` (faces Zarr), ``predictions`` (predictions Zarr) and
        optionally ``origin`` (scanner position, default 0, 0, 0). ``faces`` and
        ``predictions`` may be None (a labelled scan without face predictions, such as
        a peer's: its image IoU columns are NaN).
    metrics_csv, image_iou_csv
        Outputs, see :func:`write_tables`.
    **settings
        Keyword arguments of :func:`evaluate_scan`: ``threshold``,
        ``detection_range_m``, ``cluster_distance_m``, ``min_cluster_points``,
        ``partial_fraction``, ``fp_range_m`` (the config's ``evaluation`` section plus
        ``reprojection.threshold``).

    Returns
    -------
    pandas.DataFrame
        The metrics table (see :func:`write_tables`).

    Notes
    -----
    Scans without ground truth (no ``gt_label`` dimension) are skipped with a
    logged line; when none has ground truth both tables are written with
    their header only.  Memory is that of one :func:`evaluate_scan` at a time.
    """
    valid = {
        "threshold",
        "detection_range_m",
        "cluster_distance_m",
        "min_cluster_points",
        "partial_fraction",
        "fp_range_m",
        "min_instance_height_m",
        "chunk_points",
    }
    unknown = sorted(set(settings) - valid)
    if unknown:
        raise ConfigError(
            f"evaluate: unknown setting(s) {unknown}; valid settings are {sorted(valid)}."
        )
    results = []
    for entry in entries:
        missing = [k for k in _ENTRY_KEYS if k not in entry]
        extra = sorted(set(entry) - set(_ENTRY_KEYS) - set(_ENTRY_OPTIONAL))
        if missing or extra:
            raise ConfigError(
                f"evaluate: entry {dict(entry)!r} lacks {missing} / has unknown keys {extra}; "
                f"expected keys {list(_ENTRY_KEYS)} and optionally {list(_ENTRY_OPTIONAL)}."
            )
        if not has_ground_truth(entry["labeled"]):
            log.info(
                "%s/%s: skipped, %s has no ground truth (no gt_label dimension)",
                entry["dataset"],
                entry["scan"],
                entry["labeled"],
            )
            continue
        results.append(
            evaluate_scan(
                Path(entry["labeled"]),
                None if entry["faces"] is None else Path(entry["faces"]),
                None if entry["predictions"] is None else Path(entry["predictions"]),
                dataset=str(entry["dataset"]),
                scan=str(entry["scan"]),
                origin=entry.get("origin", (0.0, 0.0, 0.0)),
                **settings,
            )
        )
    if not results:
        log.warning("no scan with ground truth: metrics tables hold their header only")
    return write_tables(results, metrics_csv, image_iou_csv)
