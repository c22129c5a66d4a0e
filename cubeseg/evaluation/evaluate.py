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

Both are computed for the final labels (``stem_label``, ``stem_instance``) and, under the
prefix ``net_``, for the network alone: ``stem_prob >= threshold``, the depth-tested
reprojection of the face predictions before the ground rule, the refinement and the
completion, its instances formed by the evaluation's clustering.

The exact rules are in ``docs/evaluation.md``; the functions here are what the
workflow's ``evaluate`` rule calls through :func:`evaluate_all`.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import pandas as pd

from cubeseg.errors import ConfigError
from cubeseg.evaluation.metrics import count_trees, image_iou, summarize
from cubeseg.evaluation.points import has_ground_truth, read_stem_points
from cubeseg.evaluation.tables import (
    IMAGE_IOU_COLUMNS,
    NET_SUMS,
    empty_image_table,
    write_tables,
)
from cubeseg.io.stores import invalid, open_faces, open_predictions

__all__ = ["EvalSettings", "evaluate_all", "evaluate_scan", "make_entries"]

log = logging.getLogger(__name__)

_DEFAULT_CHUNK_POINTS = 2_000_000


@dataclass(frozen=True)
class EvalSettings:
    """The settings of :func:`evaluate_scan` and :func:`evaluate_all` (config ``evaluation``
    plus ``reprojection.threshold``).

    Attributes
    ----------
    threshold
        Stem probability threshold (``reprojection.threshold``) of the face images and of
        the network's point labels ``stem_prob >= threshold`` (the ``net_`` columns).
    detection_range_m
        Horizontal distance from the scanner of evaluated tree bases and points.
    cluster_distance_m, min_cluster_points
        Voxel linking distance and smallest kept instance of predicted stem
        instances (see :func:`cluster_points`).
    partial_fraction
        A TP with less than this share of its ground-truth stem points labelled
        stem is counted as partial.
    fp_range_m
        Only instances overlapping no in-range tree that have a point within this
        horizontal distance of the scanner are FPs, in both countings; ``None``: the
        detection range (trees beyond it are not scored, so finding them is no
        error). The paper's literal rule (every such instance, wherever it is)
        is always reported as ``paper_fp``, ``paper_precision``, ``paper_f1``.
    min_instance_height_m
        Predicted instances spanning less than this vertically are dropped
        (see :func:`drop_short_instances`); 0 keeps every instance.
    chunk_points
        Points decompressed at a time.
    """

    threshold: float = 0.5
    detection_range_m: float = 15.0
    cluster_distance_m: float = 0.3
    min_cluster_points: int = 10
    partial_fraction: float = 0.6
    fp_range_m: float | None = None
    min_instance_height_m: float = 1.0
    chunk_points: int = _DEFAULT_CHUNK_POINTS

    @classmethod
    def from_config(cls, settings: Mapping[str, Any]) -> EvalSettings:
        """The settings of a mapping of them; an unknown key raises :class:`ConfigError`."""
        valid = set(asdict(cls()))
        unknown = sorted(set(settings) - valid)
        if unknown:
            raise ConfigError(
                f"evaluate: unknown setting(s) {unknown}; valid settings are {sorted(valid)}."
            )
        return cls(**settings)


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


def _images(
    faces_zarr: str | os.PathLike[str] | None,
    predictions_zarr: str | os.PathLike[str] | None,
    stations: Sequence[tuple[str, Any, Any]] | None,
    cfg: EvalSettings,
    *,
    dataset: str,
    scan: str,
) -> pd.DataFrame:
    """The image table of an entry: its faces, a plot's stations' faces, or none."""
    if stations is not None:
        tables = [
            _image_table(f, p, dataset=dataset, scan=station, threshold=cfg.threshold)
            for station, f, p in stations
        ]
        return pd.concat(tables, ignore_index=True) if tables else empty_image_table()
    if predictions_zarr is None:
        return empty_image_table()
    if faces_zarr is None:
        raise ConfigError(
            f"evaluate: {dataset}/{scan} has a predictions store ({predictions_zarr}) but "
            "no faces store; the image IoU needs both (pass the scan's faces Zarr)."
        )
    return _image_table(
        faces_zarr, predictions_zarr, dataset=dataset, scan=scan, threshold=cfg.threshold
    )


def evaluate_scan(
    labeled_laz: str | os.PathLike[str],
    faces_zarr: str | os.PathLike[str] | None,
    predictions_zarr: str | os.PathLike[str] | None,
    settings: EvalSettings | None = None,
    *,
    dataset: str,
    scan: str,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    images: Sequence[tuple[str, Any, Any]] | None = None,
) -> tuple[dict[str, Any], pd.DataFrame]:
    """Evaluate one labelled scan against its ground truth.

    Parameters
    ----------
    labeled_laz
        Labelled LAS/LAZ with dimensions ``gt_label`` and ``stem_label`` (and
        ``tree_id`` for synthetic scans, ``stem_instance`` and ``stem_prob`` when the
        reproject rule wrote it); only x, y, z and the extra dimensions are
        decompressed, in chunks of ``settings.chunk_points``. Without ``stem_prob`` the
        ``net_`` columns are NaN.
    faces_zarr
        Faces store of the scan (``gt_mask``, ``point_index``, attribute ``faces``);
        not read (may be None) when ``predictions_zarr`` is None.
    predictions_zarr
        Predictions store (``prob``) of the dataset's model for that scan, or None for
        a labelled scan without face predictions (a peer such as 3DFin): then there is
        no image table and the image IoU columns are NaN.
    dataset, scan
        Names written into the row and the image table.
    settings
        :class:`EvalSettings` (threshold, detection range, clustering, partial share, FP
        range, shortest instance, chunk size); ``None``: the defaults.
    origin
        Scanner position in the file's coordinates (0, 0, 0 for scanner-centred
        scans such as the synthetic ones); ranges are measured from its x, y. For a plot
        of several stations: the plot centre.
    images
        For a plot of several stations: ``(station, faces_zarr, predictions_zarr)`` of each
        station (``faces_zarr`` and ``predictions_zarr`` are then None); the image table
        holds every station's faces, named by station.

    Returns
    -------
    (row, image_iou)
        ``row``: dict with every column of :data:`METRICS_COLUMNS` plus raw
        sums (``point_intersection``, ``point_union``, ``gt_points_in_range``,
        ``pred_points_in_range``, ``instances``, ``n_points``,
        ``gt_stem_images``, and :data:`NET_SUMS`: NaN without ``stem_prob``) used to
        aggregate scans.  ``image_iou``: one row
        per (view, face) with the columns of :data:`IMAGE_IOU_COLUMNS` plus
        the ``intersection``, ``union`` and ``gt_pixels`` pixel counts.

    Notes
    -----
    Memory: the points that are stem in the ground truth, the final labels or the
    network's labels are kept (about 45 bytes each, plus about 60 bytes each while
    clustering);
    every other point is only counted, one chunk of ``chunk_points`` (about
    30 bytes per point of working arrays) at a time.  The face images are read
    one (view, face) at a time.
    """
    cfg = EvalSettings() if settings is None else settings
    if not cfg.detection_range_m > 0:
        raise ConfigError(
            f"evaluation.detection_range_m must be > 0, got {cfg.detection_range_m!r}"
        )
    if not 0 <= cfg.partial_fraction <= 1:
        raise ConfigError(
            f"evaluation.partial_fraction must be in [0, 1], got {cfg.partial_fraction!r}"
        )
    if cfg.fp_range_m is not None and not cfg.fp_range_m > 0:
        raise ConfigError(
            f"evaluation.fp_range_m must be > 0, or null for the detection range; got "
            f"{cfg.fp_range_m!r}"
        )
    if not cfg.min_instance_height_m >= 0:
        raise ConfigError(
            f"evaluation.min_instance_height_m must be >= 0, got {cfg.min_instance_height_m!r}"
        )
    if int(cfg.min_cluster_points) < 1:
        raise ConfigError(
            f"evaluation.min_cluster_points must be >= 1, got {cfg.min_cluster_points!r}"
        )
    pts = read_stem_points(
        labeled_laz,
        detection_range_m=cfg.detection_range_m,
        origin=origin,
        chunk_points=int(cfg.chunk_points),
        threshold=float(cfg.threshold),
    )
    counts = count_trees(
        pts,
        detection_range_m=cfg.detection_range_m,
        cluster_distance_m=cfg.cluster_distance_m,
        min_cluster_points=int(cfg.min_cluster_points),
        partial_fraction=cfg.partial_fraction,
        fp_range_m=cfg.fp_range_m,
        min_instance_height_m=float(cfg.min_instance_height_m),
    )
    images = _images(faces_zarr, predictions_zarr, images, cfg, dataset=dataset, scan=scan)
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
    if pts.net is None:  # a labelled scan from elsewhere: no network probability
        row.update(dict.fromkeys(NET_SUMS, math.nan))
    else:
        row.update(
            net_point_intersection=pts.net_point_intersection,
            net_point_union=pts.net_point_union,
            net_pred_points_in_range=pts.net_pred_points_in_range,
        )
    row.update(summarize(row, images["iou"]))
    log.info(
        "%s/%s: %d trees in range, TP %d, FP %d, FN %d, partial %d, strict TP %d; "
        "F1 %.3f, point IoU %.3f, mean image IoU %.3f; network alone: recall %.3f, "
        "strict F1 %.3f, point IoU %.3f",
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
        row["net_recall"],
        row["net_strict_f1"],
        row["net_point_iou"],
    )
    return row, images


def make_entries(
    datasets: Sequence[str],
    scans: Sequence[str],
    labeled: Sequence[str | os.PathLike[str]],
    faces: Sequence[str | os.PathLike[str]],
    predictions: Sequence[str | os.PathLike[str]],
    origins: Sequence[Sequence[float]] | None = None,
    with_images: Sequence[bool] | None = None,
    plots: Mapping[str, Sequence[str]] | None = None,
    plot_range_m: float | None = None,
) -> list[dict[str, Any]]:
    """Zip parallel lists (as a Snakemake rule has them) into entries for :func:`evaluate_all`.

    ``origins`` (optional) gives each scan's scanner position in its file's
    coordinates (the config's ``origin`` of path scans; 0, 0, 0 otherwise).
    ``with_images`` (optional, one flag per item of ``datasets``) marks the items that
    have face predictions; ``faces`` and ``predictions`` then list those items only, in
    order, and the others get ``faces = predictions = None`` (no image IoU: a peer such
    as 3DFin). Without it every item has both.

    ``plots`` (optional) maps each plot of several stations among ``scans`` to its stations:
    a plot's item with images has one faces and one predictions store per station, in
    station order (its flag in ``with_images`` stands for all of them), and is scored within
    ``plot_range_m`` of its origin (the plot centre).
    """
    plots = dict(plots or {})
    if plots:
        return _plot_entries(
            datasets, scans, labeled, faces, predictions, origins, with_images, plots,
            plot_range_m,
        )  # fmt: skip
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


def _plot_entries(
    datasets: Sequence[str],
    scans: Sequence[str],
    labeled: Sequence[Any],
    faces: Sequence[Any],
    predictions: Sequence[Any],
    origins: Sequence[Sequence[float]] | None,
    with_images: Sequence[bool] | None,
    plots: Mapping[str, Sequence[str]],
    plot_range_m: float | None,
) -> list[dict[str, Any]]:
    """:func:`make_entries` with plots: a plot's item takes one faces and one predictions
    store per station from the lists."""
    flags = [True] * len(datasets) if with_images is None else [bool(f) for f in with_images]
    per_item = [len(plots[s]) if s in plots else 1 for s in scans]
    n_img = sum(n for n, f in zip(per_item, flags, strict=True) if f)
    if len(faces) != n_img or len(predictions) != n_img:
        raise ConfigError(
            f"evaluate: {n_img} faces and predictions stores expected (one per scan, one per "
            f"station of a plot, for the items with images), got {len(faces)} and "
            f"{len(predictions)}. Fix the evaluate rule's lists."
        )
    it_f, it_p = iter(faces), iter(predictions)
    entries = []
    for i, (d, s, lab) in enumerate(zip(datasets, scans, labeled, strict=True)):
        entry: dict[str, Any] = {"dataset": d, "scan": s, "labeled": lab}
        stores = [(next(it_f), next(it_p)) for _ in range(per_item[i] if flags[i] else 0)]
        entry["faces"], entry["predictions"] = (
            stores[0] if s not in plots and stores else (None, None)
        )
        if s in plots:
            entry["images"] = (
                [(st, f, p) for st, (f, p) in zip(plots[s], stores, strict=True)]
                if stores
                else None
            )
            entry["detection_range_m"] = plot_range_m
        if origins is not None:
            entry["origin"] = tuple(float(v) for v in origins[i])
        entries.append(entry)
    return entries


_ENTRY_KEYS = ("dataset", "scan", "labeled", "faces", "predictions")
_ENTRY_OPTIONAL = ("origin", "detection_range_m", "images")


def evaluate_all(
    entries: Iterable[Mapping[str, Any]],
    metrics_csv: str | os.PathLike[str],
    image_iou_csv: str | os.PathLike[str],
    settings: EvalSettings | None = None,
) -> pd.DataFrame:
    """Evaluate every (dataset, scan) entry and write the two tables.

    Parameters
    ----------
    entries
        Dicts with ``dataset``, ``scan``, ``labeled`` (labelled LAZ),
        ``faces`` (faces Zarr), ``predictions`` (predictions Zarr) and
        optionally ``origin`` (scanner position, default 0, 0, 0; a plot's centre),
        ``detection_range_m`` (this entry's range instead of the settings'; a plot's
        ``evaluation.plot_range_m``) and ``images`` (a plot's stations' faces and
        predictions, see :func:`evaluate_scan`). ``faces`` and
        ``predictions`` may be None (a labelled scan without face predictions, such as
        a peer's: its image IoU columns are NaN).
    metrics_csv, image_iou_csv
        Outputs, see :func:`write_tables`.
    settings
        :class:`EvalSettings` of every :func:`evaluate_scan` (the config's ``evaluation``
        section plus ``reprojection.threshold``: :meth:`EvalSettings.from_config`);
        ``None``: the defaults.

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
        cfg = EvalSettings() if settings is None else settings
        if entry.get("detection_range_m") is not None:
            cfg = replace(cfg, detection_range_m=float(entry["detection_range_m"]))
        results.append(
            evaluate_scan(
                Path(entry["labeled"]),
                None if entry["faces"] is None else Path(entry["faces"]),
                None if entry["predictions"] is None else Path(entry["predictions"]),
                cfg,
                dataset=str(entry["dataset"]),
                scan=str(entry["scan"]),
                origin=entry.get("origin", (0.0, 0.0, 0.0)),
                images=entry.get("images"),
            )
        )
    if not results:
        log.warning("no scan with ground truth: metrics tables hold their header only")
    return write_tables(results, metrics_csv, image_iou_csv)
