"""Figures and tables for the Snakemake report: prediction overlays and per-rule runtimes."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from PIL import Image

from cubeseg.io.files import atomic_output
from cubeseg.io.stores import open_face_images, open_predictions

__all__ = ["overlay_image", "write_overlays", "collect_runtimes", "write_inventory_figures"]

log = logging.getLogger(__name__)

PRED_COLOUR = np.array([255, 40, 40], dtype=np.float32)
GT_COLOUR = np.array([40, 255, 80], dtype=np.float32)


def overlay_image(
    rgb: np.ndarray, mask: np.ndarray, colour: np.ndarray, alpha: float = 0.55
) -> np.ndarray:
    """Tint the pixels of ``rgb`` (S, S, 3 uint8) where ``mask`` is true with ``colour``."""
    out = rgb.astype(np.float32)
    out[mask] = (1 - alpha) * out[mask] + alpha * colour
    return np.clip(out, 0, 255).astype(np.uint8)


def write_overlays(
    faces_zarr: str | Path,
    predictions_zarr: str | Path,
    out_dir: str | Path,
    *,
    threshold: float = 0.5,
) -> list[str]:
    """Write one PNG per view and face: the face, the prediction and the ground truth.

    Each image holds three panels side by side: the face as projected; the face with the
    pixels whose stem probability is at least ``threshold`` tinted red; the face with the
    ground-truth stem pixels tinted green (the third panel is left out when the scan has
    no ground truth). Files are named ``v{view}_{face}.png``.

    Returns the names of the written files.
    """
    faces, rgb_all, _ = open_face_images(faces_zarr)
    prob_all = open_predictions(predictions_zarr, faces, faces_zarr, attributes=False)["prob"]
    names: Sequence[str] = list(faces.attrs["faces"])
    has_gt = "gt_mask" in faces
    written = []
    with atomic_output(out_dir, directory=True) as tmp:
        for v in range(rgb_all.shape[0]):
            for f, face in enumerate(names):
                rgb = np.asarray(rgb_all[v, f])
                prob = np.asarray(prob_all[v, f])
                panels = [
                    rgb,
                    overlay_image(rgb, np.nan_to_num(prob, nan=0.0) >= threshold, PRED_COLOUR),
                ]
                if has_gt:
                    panels.append(
                        overlay_image(rgb, np.asarray(faces["gt_mask"][v, f]) > 0, GT_COLOUR)
                    )
                gap = np.full((rgb.shape[0], 4, 3), 255, dtype=np.uint8)
                row = [panels[0]]
                for p in panels[1:]:
                    row += [gap, p]
                name = f"v{v}_{face}.png"
                Image.fromarray(np.concatenate(row, axis=1)).save(tmp / name)
                written.append(name)
    log.info("wrote %d overlays to %s", len(written), out_dir)
    return written


def collect_runtimes(
    benchmark_files: Sequence[str | Path],
    out_csv: str | Path,
    out_png: str | Path | None = None,
    root: str | Path = "results/benchmarks",
) -> pd.DataFrame:
    """Gather Snakemake ``benchmark:`` files into one table of runtimes per rule and job.

    ``benchmark_files`` are the files of the jobs to report (the workflow passes those of
    its config's jobs); a listed file that does not exist (a job the DAG did not need) is
    left out with a log line. Columns: ``rule``, ``job`` (the wildcards part of the path),
    ``seconds``, ``max_rss_mb``, ``cpu_time_s``. A bar chart of the total seconds per rule
    is written to ``out_png``.
    """
    rows = []
    root = Path(root)
    for path in map(Path, benchmark_files):
        if not path.is_file():
            log.info("%s: no benchmark file (its job was not part of this run)", path)
            continue
        table = pd.read_csv(path, sep="\t")
        try:
            rel = path.relative_to(root)
        except ValueError:
            rel = Path(path.name)
        rule = rel.parts[0] if len(rel.parts) > 1 else rel.stem
        job = str(rel.with_suffix(""))[len(rule) + 1 :] if len(rel.parts) > 1 else ""
        rows.append(
            {
                "rule": rule,
                "job": job,
                "seconds": float(table["s"].iloc[-1]),
                "max_rss_mb": float(table["max_rss"].iloc[-1]) if "max_rss" in table else np.nan,
                "cpu_time_s": float(table["cpu_time"].iloc[-1]) if "cpu_time" in table else np.nan,
            }
        )
    frame = pd.DataFrame(rows, columns=["rule", "job", "seconds", "max_rss_mb", "cpu_time_s"])
    frame = frame.sort_values(["rule", "job"]).reset_index(drop=True)
    with atomic_output(out_csv) as tmp:
        frame.to_csv(tmp, index=False)
    if out_png is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        totals = frame.groupby("rule")["seconds"].sum().sort_values()
        fig, ax = plt.subplots(figsize=(7, 0.35 * max(len(totals), 3) + 1))
        ax.barh(totals.index, totals.to_numpy(), color="#4c72b0")
        ax.set_xlabel("wall time, summed over jobs (s)")
        ax.set_title("cubeseg runtime per rule")
        fig.tight_layout()
        with atomic_output(out_png) as tmp:
            fig.savefig(tmp, format="png", dpi=110)
        plt.close(fig)
    return frame


@dataclass(frozen=True)
class _MapPanel:
    """What one panel of the plot map shows: a model's inventory of a scan, around its scanner."""

    model: str
    scan: str
    scanner_xy: np.ndarray
    detection_range_m: float


def _map_panel(
    ax: Any, panel: _MapPanel, inv: pd.DataFrame, truth: pd.DataFrame | None, *,
    match_distance_m: float, circle_scale: float,
) -> tuple[dict[str, Any], pd.DataFrame] | None:  # fmt: skip
    """Draw one scan's panel; return the inventory's score against the truth (None without)."""
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Circle

    from cubeseg.inventory.inventory_metrics import score_inventory

    sxy, detection_range_m = panel.scanner_xy, panel.detection_range_m
    half = detection_range_m + 2.0  # the detection range and a margin
    title = f"{panel.model} / {panel.scan}"
    scored = None
    if truth is not None:
        t = truth[truth["n_stem_points"] > 0] if "n_stem_points" in truth else truth
        ax.add_collection(
            PatchCollection(
                [Circle((x, y), d / 2 * circle_scale) for x, y, d in
                 zip(t["x"], t["y"], t["dbh_m"], strict=True)],
                facecolor="none", edgecolor="#2ca02c", linewidth=1.4, zorder=3,
            )
        )  # fmt: skip
        figs, pairs = score_inventory(
            inv,
            truth,
            scanner_xy=sxy,
            detection_range_m=detection_range_m,
            match_distance_m=match_distance_m,
        )
        scored = (figs, pairs)
        title += (
            f"\n{figs['with_dbh']}/{figs['trees']} trees with a DBH, "
            f"RMSE {figs['dbh_rmse_cm']:.2f} cm"
        )
    has = np.isfinite(inv["dbh_m"].to_numpy(np.float64))
    d = inv[has]
    ax.add_collection(
        PatchCollection(
            [Circle((x, y), dd / 2 * circle_scale) for x, y, dd in
             zip(d["x"], d["y"], d["dbh_m"], strict=True)],
            facecolor="#ff7f0e", alpha=0.45, edgecolor="#d62728", linewidth=0.8,
        )
    )  # fmt: skip
    ax.plot(inv["x"][~has], inv["y"][~has], "x", color="0.45", markersize=5)
    ax.plot(*sxy, marker="*", color="k", markersize=12)
    ax.add_patch(Circle(tuple(sxy), detection_range_m, fill=False, linestyle="--", color="0.5"))
    ax.set_xlim(sxy[0] - half, sxy[0] + half)
    ax.set_ylim(sxy[1] - half, sxy[1] + half)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=10)
    return scored


def _dbh_scatter(
    ax: Any, model: str, pairs: pd.DataFrame, trees: int, with_dbh: int, detection_range_m: float
) -> dict[str, float]:
    """Predicted against true DBH of the matched trees; return the pooled figures."""
    ok = np.isfinite(pairs["dbh_m"].to_numpy(np.float64))
    p = pairs[ok]
    err = 100 * (p["dbh_m"] - p["true_dbh_m"])
    out = {
        "dbh_rmse_cm": float(np.sqrt(np.mean(err**2))) if len(p) else np.nan,
        "dbh_bias_cm": float(np.mean(err)) if len(p) else np.nan,
        "dbh_share": with_dbh / trees if trees else 0.0,
    }
    for scan, g in p.groupby("scan", sort=False):
        ax.plot(100 * g["true_dbh_m"], 100 * g["dbh_m"], "o", alpha=0.75, label=scan)
    hi = 100 * float(np.nanmax(pairs[["true_dbh_m", "dbh_m"]].to_numpy())) * 1.05
    ax.plot([0, hi], [0, hi], "k-", linewidth=0.8)
    ax.set_xlim(0, hi)
    ax.set_ylim(0, hi)
    ax.set_aspect("equal")
    ax.set_xlabel("true DBH (cm)")
    ax.set_ylabel("inventory DBH (cm)")
    ax.legend(loc="upper left")
    ax.set_title(
        f"{model}: DBH of matched trees within {detection_range_m:g} m\n"
        f"{with_dbh}/{trees} with a DBH, RMSE {out['dbh_rmse_cm']:.2f} cm, "
        f"bias {out['dbh_bias_cm']:+.2f} cm",
        fontsize=10,
    )
    return out


def _dbh_histogram(ax: Any, model: str, inventories: Sequence[pd.DataFrame]) -> None:
    """Without any truth: a histogram of the predicted DBHs."""
    dbh = []
    for inv in inventories:
        v = inv["dbh_m"].to_numpy(np.float64)
        dbh.append(100 * v[np.isfinite(v)])
    values = np.concatenate(dbh) if dbh else np.empty(0)
    ax.hist(values, bins=30, color="#ff7f0e")
    ax.set_xlabel("inventory DBH (cm)")
    ax.set_ylabel("trees")
    ax.set_title(f"{model}: DBH of {len(values)} stems (no truth)", fontsize=10)


def write_inventory_figures(
    model: str,
    scans: Sequence[str],
    inventories: Sequence[str | Path],
    truths: Sequence[str | Path | None],
    scanners: Sequence[Sequence[float]],
    out_map: str | Path,
    out_dbh: str | Path,
    *,
    detection_range_m: float = 15.0,
    match_distance_m: float = 0.5,
    circle_scale: float = 5.0,
) -> dict[str, float]:
    """The inventory's plot map and DBH scatter of one model over its scans (two PNGs).

    The map has one panel per scan, the detection range around the scanner: each tree as a
    circle at its breast-height position, drawn ``circle_scale`` times its diameter (truth
    green, the inventory orange; inventory stems without a DBH as grey crosses). The
    scatter plots the predicted against the true DBH of every matched tree
    (:func:`cubeseg.inventory.inventory_metrics.score_inventory`) with the 1:1 line and the pooled figures;
    without any truth table it is a histogram of the predicted DBHs.

    Returns the pooled ``dbh_rmse_cm``, ``dbh_bias_cm`` and ``dbh_share`` (NaN without truth).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cubeseg.inventory.table import read_inventory

    n = len(scans)
    if not (len(inventories) == len(truths) == len(scanners) == n):
        raise ValueError("scans, inventories, truths and scanners must be parallel lists")
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, 5.2 * rows), squeeze=False)
    all_pairs = []
    trees = with_dbh = 0
    for k, (scan, inv_path, truth_path, sc) in enumerate(
        zip(scans, inventories, truths, scanners, strict=True)
    ):
        truth = pd.read_csv(truth_path) if truth_path else None
        panel = _MapPanel(model, scan, np.asarray(sc, dtype=np.float64)[:2], detection_range_m)
        scored = _map_panel(
            axes[k // cols, k % cols], panel, read_inventory(inv_path), truth,
            match_distance_m=match_distance_m, circle_scale=circle_scale,
        )  # fmt: skip
        if scored is not None:
            figs, pairs = scored
            all_pairs.append(pairs.assign(scan=scan))
            trees += figs["trees"]
            with_dbh += figs["with_dbh"]
    for k in range(n, rows * cols):
        axes[k // cols, k % cols].axis("off")
    fig.suptitle(
        f"Plot map, {model}: truth (green rings) and inventory (orange; grey x: no DBH), "
        f"circles {circle_scale:g}x the DBH; dashed: {detection_range_m:g} m",
        fontsize=10,
    )
    fig.tight_layout()
    with atomic_output(out_map) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    pairs = pd.concat(all_pairs, ignore_index=True) if all_pairs else pd.DataFrame()
    if len(pairs):
        out = _dbh_scatter(ax, model, pairs, trees, with_dbh, detection_range_m)
    else:
        out = {"dbh_rmse_cm": np.nan, "dbh_bias_cm": np.nan, "dbh_share": np.nan}
        _dbh_histogram(ax, model, [read_inventory(path) for path in inventories])
    fig.tight_layout()
    with atomic_output(out_dbh) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return out
