"""Figures and tables for the Snakemake report: prediction overlays and per-rule runtimes."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import zarr
from PIL import Image

from cubeseg._io import atomic_output
from cubeseg.cubemap import open_face_images
from cubeseg.errors import FormatError

__all__ = ["overlay_image", "write_overlays", "collect_runtimes"]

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
    preds = zarr.open_group(str(predictions_zarr), mode="r")
    if "prob" not in preds:
        raise FormatError(f"{predictions_zarr} must hold 'prob'; rerun the infer rule")
    prob_all = preds["prob"]
    if tuple(rgb_all.shape[:4]) != tuple(prob_all.shape):
        raise FormatError(
            f"faces {faces_zarr} have shape {rgb_all.shape[:4]} but predictions "
            f"{predictions_zarr} have {prob_all.shape}; rerun the infer rule"
        )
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

    Columns: ``rule``, ``job`` (the wildcards part of the path), ``seconds``, ``max_rss_mb``,
    ``cpu_time_s``. A bar chart of the total seconds per rule is written to ``out_png``.
    """
    rows = []
    root = Path(root)
    for path in map(Path, benchmark_files):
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
