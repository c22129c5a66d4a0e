"""Scoring inventories against the truth: ``results/inventory_metrics.csv`` (rule inventory_metrics).

Each (model, scan) inventory with a truth table (``{scan}.trees.csv``) is matched to the
true trees one to one by the distance of their bases (:func:`score_inventory`); the
figures of every scan and, pooled, of every model are written by
:func:`write_inventory_metrics` (``docs/inventory.md``).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from cubeseg.inventory.table import read_inventory
from cubeseg.io.files import atomic_output

__all__ = ["METRICS_COLUMNS", "score_inventory", "write_inventory_metrics"]

log = logging.getLogger(__name__)

#: Columns of ``inventory_metrics.csv``.
METRICS_COLUMNS: tuple[str, ...] = (
    "model",
    "scan",
    "trees",
    "matched",
    "with_dbh",
    "dbh_share",
    "dbh_rmse_cm",
    "dbh_bias_cm",
    "dbh_max_error_cm",
    "position_rmse_cm",
    "position_rmse_all_cm",
    "base_rmse_cm",
    "extra",
    "rows",
)


def _match(
    t: pd.DataFrame, inv: pd.DataFrame, match_distance_m: float
) -> tuple[pd.DataFrame, set[int]]:
    """Trees and rows paired one to one by the distance of their bases (Hungarian
    algorithm, pairs at most ``match_distance_m`` apart); the pairs and the matched rows."""
    from scipy.optimize import linear_sum_assignment

    tb = t[["base_x", "base_y"]].to_numpy(np.float64)
    pb = inv[["base_x", "base_y"]].to_numpy(np.float64)
    pairs = pd.DataFrame(
        columns=["tree_id", "row_id", "true_dbh_m", "dbh_m", "position_err_m", "base_err_m"]
    )
    matched_rows: set[int] = set()
    if len(tb) and len(pb):
        d = np.hypot(tb[:, None, 0] - pb[None, :, 0], tb[:, None, 1] - pb[None, :, 1])
        d = np.where(np.isfinite(d), d, np.inf)
        big = 1e6
        cost = np.where(d <= match_distance_m, d, big)
        ti, pi = linear_sum_assignment(cost)
        ok = cost[ti, pi] < big
        ti, pi = ti[ok], pi[ok]
        matched_rows = set(pi.tolist())
        pos = np.hypot(
            t["x"].to_numpy()[ti] - inv["x"].to_numpy()[pi],
            t["y"].to_numpy()[ti] - inv["y"].to_numpy()[pi],
        )
        pairs = pd.DataFrame(
            {
                "tree_id": t["tree_id"].to_numpy()[ti],
                "row_id": inv["tree_id"].to_numpy()[pi],
                "true_dbh_m": t["dbh_m"].to_numpy(np.float64)[ti],
                "dbh_m": inv["dbh_m"].to_numpy(np.float64)[pi],
                "position_err_m": pos,
                "base_err_m": d[ti, pi],
            }
        )
    return pairs, matched_rows


def score_inventory(
    inventory: pd.DataFrame,
    truth: pd.DataFrame,
    *,
    scanner_xy: Sequence[float] = (0.0, 0.0),
    detection_range_m: float = 15.0,
    match_distance_m: float = 0.5,
) -> tuple[dict[str, Any], pd.DataFrame]:
    """Score an inventory against a scan's truth table (``{scan}.trees.csv``).

    Parameters
    ----------
    inventory
        The inventory (:data:`INVENTORY_COLUMNS`).
    truth
        The tree table: ``tree_id``, ``base_x, base_y``, ``x, y`` (at 1.3 m), ``dbh_m`` and,
        when present, ``n_stem_points`` (trees without stem points in the scan are not
        counted).
    scanner_xy
        Horizontal scanner position.
    detection_range_m
        Trees whose base lies within this horizontal distance of the scanner are scored.
    match_distance_m
        A row and a tree match when their bases are at most this far apart horizontally
        (one to one, the smallest summed distance: Hungarian algorithm).

    Returns
    -------
    (dict, DataFrame)
        The figures (:data:`METRICS_COLUMNS` without ``model`` and ``scan``, plus the sums
        ``dbh_sq_err``, ``dbh_err``, ``pos_sq_err``, ``base_sq_err``) and the matched pairs
        (``tree_id`` of the truth, ``row_id``, ``true_dbh_m``, ``dbh_m``, position errors).
    """
    sx, sy = (float(v) for v in scanner_xy[:2])
    t = truth
    if "n_stem_points" in t.columns:
        t = t[t["n_stem_points"] > 0]
    t = t[np.hypot(t["base_x"] - sx, t["base_y"] - sy) <= detection_range_m].reset_index(drop=True)
    inv = inventory.reset_index(drop=True)
    pb = inv[["base_x", "base_y"]].to_numpy(np.float64)
    pairs, matched_rows = _match(t, inv, match_distance_m)
    in_range = np.hypot(pb[:, 0] - sx, pb[:, 1] - sy) <= detection_range_m
    extra = int(sum(1 for i in np.flatnonzero(in_range) if i not in matched_rows))
    has = np.isfinite(pairs["dbh_m"].to_numpy(np.float64)) if len(pairs) else np.zeros(0, bool)
    err = (pairs["dbh_m"].to_numpy(np.float64) - pairs["true_dbh_m"].to_numpy(np.float64))[has]
    pos_err = pairs["position_err_m"].to_numpy(np.float64)
    base_err = pairs["base_err_m"].to_numpy(np.float64)
    figures = {
        "trees": int(len(t)),
        "matched": int(len(pairs)),
        "with_dbh": int(has.sum()),
        "extra": extra,
        "rows": int(len(inv)),
        "dbh_sq_err": float(np.sum(err**2)),
        "dbh_err": float(np.sum(err)),
        "dbh_max_err": float(np.max(np.abs(err))) if err.size else np.nan,
        "pos_sq_err": float(np.sum(pos_err[has] ** 2)),
        "pos_all_sq_err": float(np.sum(pos_err**2)),
        "base_sq_err": float(np.sum(base_err**2)),
    }
    figures.update(_ratios(figures))
    return figures, pairs


def _ratios(f: Mapping[str, Any]) -> dict[str, float]:
    """The shares and RMS figures of summed counts (cm)."""
    w, m = f["with_dbh"], f["matched"]
    return {
        "dbh_share": f["with_dbh"] / f["trees"] if f["trees"] else 0.0,
        "dbh_rmse_cm": 100 * math.sqrt(f["dbh_sq_err"] / w) if w else np.nan,
        "dbh_bias_cm": 100 * f["dbh_err"] / w if w else np.nan,
        "dbh_max_error_cm": 100 * f["dbh_max_err"] if w else np.nan,
        "position_rmse_cm": 100 * math.sqrt(f["pos_sq_err"] / w) if w else np.nan,
        "position_rmse_all_cm": 100 * math.sqrt(f["pos_all_sq_err"] / m) if m else np.nan,
        "base_rmse_cm": 100 * math.sqrt(f["base_sq_err"] / m) if m else np.nan,
    }


def write_inventory_metrics(
    entries: Sequence[Mapping[str, Any]],
    out_csv: str | os.PathLike[str],
    *,
    detection_range_m: float = 15.0,
    match_distance_m: float = 0.5,
) -> pd.DataFrame:
    """Score every (model, scan) inventory that has a truth table; write ``inventory_metrics.csv``.

    Parameters
    ----------
    entries
        One mapping per (model, scan): ``model``, ``scan``, ``inventory`` (CSV path),
        ``truth`` (``{scan}.trees.csv`` path, or None for a scan without truth: skipped)
        and ``scanner`` (its scanner position, [x, y] or [x, y, z]; a plot's centre), and
        optionally ``detection_range_m`` (this entry's range instead of the keyword's: a
        plot's ``evaluation.plot_range_m``).
    out_csv
        Output CSV, written atomically: one row per scored (model, scan), then one row
        per model with scan ``all`` (counts summed, figures recomputed from the sums).
    detection_range_m, match_distance_m
        See :func:`score_inventory`.

    Returns
    -------
    pandas.DataFrame
        The table written (:data:`METRICS_COLUMNS`).
    """
    rows: list[dict[str, Any]] = []
    sums: dict[str, dict[str, Any]] = {}
    for e in entries:
        if not e.get("truth"):
            log.info("%s/%s: no truth table, not scored", e["model"], e["scan"])
            continue
        truth = pd.read_csv(e["truth"])
        inv = read_inventory(e["inventory"])
        fig, _ = score_inventory(
            inv,
            truth,
            scanner_xy=e.get("scanner", (0.0, 0.0)),
            detection_range_m=float(e.get("detection_range_m") or detection_range_m),
            match_distance_m=match_distance_m,
        )
        rows.append({"model": e["model"], "scan": e["scan"], **fig})
        acc = sums.setdefault(e["model"], {})
        for k in ("trees", "matched", "with_dbh", "extra", "rows", "dbh_sq_err", "dbh_err",
                  "pos_sq_err", "pos_all_sq_err", "base_sq_err"):  # fmt: skip
            acc[k] = acc.get(k, 0) + fig[k]
        acc["dbh_max_err"] = np.nanmax([acc.get("dbh_max_err", np.nan), fig["dbh_max_err"]])
    for model, acc in sums.items():
        rows.append({"model": model, "scan": "all", **acc, **_ratios(acc)})
    df = pd.DataFrame(rows, columns=list(METRICS_COLUMNS))
    with atomic_output(out_csv) as tmp:
        df.to_csv(tmp, index=False, float_format="%.4f")
    return df
