"""The evaluation's two tables: ``results/metrics.csv`` and ``results/image_iou.csv``.

Their columns are defined here once; docs/evaluation.md describes each.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterable, Mapping
from typing import Any

import pandas as pd

from cubeseg.errors import ConfigError
from cubeseg.evaluation.metrics import NET, summarize
from cubeseg.io.files import atomic_output

__all__ = [
    "IMAGE_IOU_COLUMNS",
    "METRICS_COLUMNS",
    "NET_SUMS",
    "empty_image_table",
    "write_tables",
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
    # the network alone (stem_prob >= threshold, instances clustered); NaN without stem_prob
    "net_tp",
    "net_fp",
    "net_fn",
    "net_partial",
    "net_precision",
    "net_recall",
    "net_f1",
    "net_strict_tp",
    "net_strict_fp",
    "net_strict_fn",
    "net_strict_f1",
    "net_point_iou",
    "net_paper_fp",
    "net_paper_precision",
    "net_paper_f1",
]

#: Columns of ``results/image_iou.csv``, in order.
IMAGE_IOU_COLUMNS: list[str] = ["dataset", "scan", "view", "face", "iou"]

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
#: The summed columns of the network's own labels: NaN in the row of a scan without
#: ``stem_prob``, and in its dataset's ``all`` row (a sum over part of the scans would not
#: compare with the final columns). Written as integers, empty for NaN.
NET_SUMS = [
    *(f"{NET}{c}" for c in _COUNT_COLUMNS if c != "trees"),
    f"{NET}point_intersection",
    f"{NET}point_union",
    f"{NET}pred_points_in_range",
    f"{NET}instances",
]

#: The scan name of the per-dataset rows.
ALL = "all"


def empty_image_table() -> pd.DataFrame:
    """The image table of a scan without face predictions: no rows."""
    columns = [*IMAGE_IOU_COLUMNS, "intersection", "union", "gt_pixels"]
    return pd.DataFrame({c: pd.Series(dtype="object") for c in columns}).astype(
        {"view": "int64", "iou": "float64", "intersection": "int64", "union": "int64",
         "gt_pixels": "int64"}
    )  # fmt: skip


def _tables(
    per_scan_results: Iterable[tuple[Mapping[str, Any], pd.DataFrame]],
) -> tuple[pd.DataFrame, pd.DataFrame]:
    results = list(per_scan_results)
    for row, _ in results:
        if row["scan"] == ALL:
            raise ConfigError(
                f"scan name '{ALL}' (dataset {row['dataset']}) is reserved for the per-dataset "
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
        total: dict[str, Any] = {"dataset": ds, "scan": ALL}
        for col in _COUNT_COLUMNS + _RAW_COLUMNS:
            total[col] = int(sum(int(r.get(col, 0)) for r in scan_rows))
        for col in NET_SUMS:
            values = [r.get(col, math.nan) for r in scan_rows]
            total[col] = math.nan if any(pd.isna(values)) else int(sum(int(v) for v in values))
        total.update(summarize(total, images.loc[images["dataset"] == ds, "iou"]))
        rows.append(total)
    columns = METRICS_COLUMNS + _RAW_COLUMNS + [c for c in NET_SUMS if c not in METRICS_COLUMNS]
    metrics = pd.DataFrame.from_records(rows, columns=columns)
    metrics = metrics.astype({c: "Int64" for c in NET_SUMS})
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
        unions; the ``net_`` columns the same way from the ``net_`` sums, NaN (empty)
        when a scan of the dataset has none (:data:`NET_SUMS`).  Columns exactly
        :data:`METRICS_COLUMNS`.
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
