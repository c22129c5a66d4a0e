"""Ablation of the steps after the network, on the outputs of a finished run.

Takes a workflow folder where ``snakemake -c2 results/metrics.csv`` has run (its
``results/spherical``, ``faces``, ``models``, ``predictions`` and the synthetic scans) and
re-labels and re-scores every (model, scan) pair under each variant, in a scratch folder:

* ``paper``: the paper's pixel reprojection (every point of a pixel takes its label), no
  ground;
* ``depth``: depth-tested reprojection (ours), no ground;
* ``depth+ground``: and ground points (CSF) are never stem (``ground.forbid_stem``);
* ``+shape``: and stem instances must look like stems (``refinement``: bands, shape
  tests, reaching the ground, joining; no line-of-sight tests, no completion);
* ``+sight``: and the two line-of-sight tests (a stem whose foot is hidden by something
  nearer is kept, ``occluded_base``; a stem that ends in free space is a pole,
  ``open_top_share``);
* ``+complete``: and the kept stems' missed points are labelled, ground points excepted;
* ``+foot``: and the stems' feet, which the ground filter took, join them
  (``foot_min_height_m``): the default configuration;
* ``panorama``: the default configuration on equirectangular panorama tiles instead of
  cube faces (the same networks; ``cubemap.project_to_panorama``), the paper's argument
  against panoramas (networks only);
* ``pz``: the default with the top face too (``projection.faces: [px, py, nx, ny, pz]``),
  for the stem points above 45 degrees;
* ``flip``: the default with flip test-time augmentation (``inference.flip``);
* ``yaw45``: the default with a second cube turned by 45 degrees
  (``projection.yaw_offsets_deg: [0, 45]``), its probabilities fused in reprojection;
* ``3dfin``: the 3DFin peer's labelled scans (``results/labeled/3dfin``) when the run
  has them;
* the colour baseline (a per-pixel colour classifier of the cube faces) only as the
  workflow runs it (``depth``: colour only) and with the default 3D steps (``+foot``);
* ``mask`` (only with ``--variants``): the default with ground pixels black before
  inference (``ground.mask_faces``; networks only);
* ``no_short`` (only with ``--variants``): the default with ``refinement.join_short: false``
  (short upright pieces rejected before the joining, as before that setting).

Printed: one Markdown table, a row per (variant, model) over all the run's scans, with
recall, F1, strict F1, point IoU, the partial share of TPs (FPs counted within the
detection range; ``paper_f1`` is the paper's rule) and ``above45_recall``, the share of
the in-range ground-truth stem points above 45 degrees of elevation (where no horizontal
face looks) that are labelled stem. The CSV of every row is written to ``--out``.

Usage::

    python benchmarks/ablation.py RUN_DIR --scans val101 val102 [--out ablation.csv]
    python benchmarks/ablation.py RUN_DIR --scans val101 val102 \
        --markdown docs/ablation.md --section validation

``--markdown`` replaces the section between ``<!-- ablation:NAME -->`` and
``<!-- /ablation:NAME -->`` of that file with the table (and appends the section when the
file has none), so ``docs/ablation.md`` is made by this command.
"""

from __future__ import annotations

import argparse
import datetime
import logging
import re
import tempfile
from pathlib import Path
from typing import Any

import pandas as pd

from cubeseg.evaluation.evaluate import evaluate_scan
from cubeseg.evaluation.tables import write_tables
from cubeseg.pointcloud.ground import write_ground
from cubeseg.pointcloud.refine import COMPLETE_DEFAULTS, REFINE_DEFAULTS
from cubeseg.projection.cubemap import write_faces
from cubeseg.projection.reproject import ReprojectSettings, label_scan
from cubeseg.segmentation.infer import predict_faces

_SHAPE = {**REFINE_DEFAULTS, "occluded_base": False, "open_top_share": None}
_SIGHT = dict(REFINE_DEFAULTS)
_DEFAULT = {**REFINE_DEFAULTS, **COMPLETE_DEFAULTS, "complete": True}

#: variant -> (reprojection mode, ground, refinement settings or None, faces, mask);
#: faces: "cube", "panorama", "pz" (with the top face), "flip" (cube, flip TTA), "yaw45"
#: (cubes at 0 and 45 deg)
VARIANTS: dict[str, tuple[str, bool, dict[str, Any] | None, str, bool]] = {
    "paper": ("pixel", False, None, "cube", False),
    "depth": ("depth", False, None, "cube", False),
    "depth+ground": ("depth", True, None, "cube", False),
    "+shape": ("depth", True, {**_SHAPE, "complete": False}, "cube", False),
    "+sight": ("depth", True, {**_SIGHT, "complete": False}, "cube", False),
    "+complete": ("depth", True, {**_DEFAULT, "foot_min_height_m": None}, "cube", False),
    "+foot": ("depth", True, _DEFAULT, "cube", False),
    "panorama": ("depth", True, _DEFAULT, "panorama", False),
    "pz": ("depth", True, _DEFAULT, "pz", False),
    "flip": ("depth", True, _DEFAULT, "flip", False),
    "yaw45": ("depth", True, _DEFAULT, "yaw45", False),
    "mask": ("depth", True, _DEFAULT, "cube", True),
    "no_short": ("depth", True, {**_DEFAULT, "join_short": False}, "cube", False),
}
DEFAULT_VARIANTS = [v for v in VARIANTS if v not in ("mask", "no_short")] + ["3dfin"]
BASELINE = "color_baseline"
DEFAULT_MODELS = ["dataset1", "dataset2", BASELINE]


def above45_counts(labeled_laz: Path, detection_range_m: float = 15.0) -> tuple[int, int]:
    """(labelled, all) in-range ground-truth stem points above 45 degrees of elevation."""
    import laspy
    import numpy as np

    las = laspy.read(labeled_laz)
    x, y, z = (np.asarray(las[c], dtype=np.float64) for c in ("x", "y", "z"))
    r = np.hypot(x, y)
    high = (np.asarray(las["gt_label"]) == 1) & (r <= detection_range_m) & (z > r)
    return int(np.count_nonzero(high & (np.asarray(las["stem_label"]) == 1))), int(high.sum())


def checkpoint(res: Path, model: str, scan: str) -> Path:
    """The checkpoint that labels ``scan``: ``models/MODEL.pt``, or a self-trained model's
    held-out ``models/MODEL/SCAN.pt`` or transductive ``models/MODEL/all.pt``."""
    for path in (res / "models" / f"{model}.pt", res / "models" / model / f"{scan}.pt",
                 res / "models" / model / "all.pt"):  # fmt: skip
        if path.exists():
            return path
    raise FileNotFoundError(f"no checkpoint of {model} for {scan} under {res / 'models'}")


def run(
    run_dir: Path, scans: list[str], models: list[str], variants: list[str], scratch: Path
) -> pd.DataFrame:
    res = run_dir / "results"
    rows = []
    for scan in scans:
        parquet = res / "spherical" / f"{scan}.parquet"
        faces = res / "faces" / f"{scan}.zarr"
        laz = res / "scans" / f"{scan}.laz"
        ground = scratch / "ground" / f"{scan}.parquet"
        write_ground(parquet, ground)
        pan = scratch / "panorama" / f"{scan}.zarr"
        if "panorama" in variants:
            write_faces(parquet, pan, projection="panorama")
        yaw = scratch / "yaw45" / f"{scan}.zarr"
        if "yaw45" in variants:
            write_faces(parquet, yaw, yaw_offsets_deg=(0, 45))
        top = scratch / "pz" / f"{scan}.zarr"
        if "pz" in variants:
            write_faces(parquet, top, faces=("px", "py", "nx", "ny", "pz"))
        for variant in variants:
            if variant == "3dfin":
                out = res / "labeled" / "3dfin" / f"{scan}.laz"
                if not out.exists():
                    logging.warning("no %s: the 3dfin rows are left out", out)
                    continue
                row, images = evaluate_scan(out, faces, None, dataset="3dfin", scan=scan)
                row["above45"] = above45_counts(out)
                rows.append((variant, row, images))
                continue
            mode, use_ground, refinement, projection, mask = VARIANTS[variant]
            for model in models:
                if model == BASELINE and variant not in ("depth", "+foot"):
                    continue  # the colour baseline: as it runs (colour only), and with 3D steps
                faces_v = {"panorama": pan, "yaw45": yaw, "pz": top}.get(projection, faces)
                pred_v = res / "predictions" / model / f"{scan}.zarr"
                if projection != "cube" or mask:
                    pred_v = scratch / variant / model / f"{scan}.zarr"
                    predict_faces(
                        checkpoint(res, model, scan), faces_v, pred_v, threads=2,
                        ground_parquet=ground if mask else None, flip=projection == "flip",
                    )  # fmt: skip
                out = scratch / variant / model / f"{scan}.laz"
                out.parent.mkdir(parents=True, exist_ok=True)
                label_scan(
                    parquet, faces_v, pred_v, laz, out,
                    ReprojectSettings(mode=mode, refinement=refinement),
                    ground_parquet=ground if use_ground else None,
                )  # fmt: skip
                row, images = evaluate_scan(out, faces_v, pred_v, dataset=model, scan=scan)
                row["above45"] = above45_counts(out)
                rows.append((variant, row, images))
                out.unlink()
    tables = []
    for variant in variants:
        sel = [(r, i) for v, r, i in rows if v == variant]
        if not sel:
            continue
        m = write_tables(sel, scratch / f"{variant}.csv", scratch / f"{variant}.images.csv")
        m.insert(0, "variant", variant)
        hits = {}
        for r, _ in sel:
            h = hits.setdefault(r["dataset"], [0, 0])
            h[0] += r["above45"][0]
            h[1] += r["above45"][1]
        m["above45_recall"] = [
            (hits[d][0] / hits[d][1] if hits.get(d, [0, 0])[1] else float("nan"))
            if s == "all"
            else float("nan")
            for d, s in zip(m["dataset"], m["scan"], strict=True)
        ]
        tables.append(m)
    return pd.concat(tables, ignore_index=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--scans", nargs="+", required=True)
    ap.add_argument("--models", nargs="+", default=DEFAULT_MODELS)
    ap.add_argument("--variants", nargs="+", default=DEFAULT_VARIANTS, choices=[*VARIANTS, "3dfin"])
    ap.add_argument("--out", type=Path, default=None, help="CSV of every row")
    ap.add_argument("--markdown", type=Path, default=None, help="Markdown file to update")
    ap.add_argument("--section", default="results", help="section name in --markdown")
    ap.add_argument("--run-label", default=None, help="how the table names RUN_DIR")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    with tempfile.TemporaryDirectory() as tmp:
        table = run(args.run_dir, args.scans, args.models, args.variants, Path(tmp))
    if args.out:
        table.to_csv(args.out, index=False)
    text = markdown_table(
        table, args.scans, args.run_label or str(args.run_dir),
        None if args.models == DEFAULT_MODELS else args.models,
        None if args.variants == DEFAULT_VARIANTS else args.variants,
    )  # fmt: skip
    print(text)
    if args.markdown:
        update_section(args.markdown, args.section, text)


def markdown_table(
    table: pd.DataFrame,
    scans: list[str],
    run_dir: str,
    models: list[str] | None = None,
    variants: list[str] | None = None,
) -> str:
    """The ``all`` rows of every (variant, model) as a Markdown table."""
    allrows = table[table["scan"] == "all"].copy()
    allrows["partial_share"] = allrows["partial"] / allrows["tp"].where(allrows["tp"] > 0)
    cols = ["variant", "dataset", "recall", "f1", "strict_f1", "point_iou", "partial_share",
            "paper_f1", "above45_recall", "image_iou_mean"]  # fmt: skip
    lines = [
        f"Scans {', '.join(scans)} of {run_dir}, {datetime.date.today().isoformat()}, "
        f"`python benchmarks/ablation.py RUN_DIR --scans {' '.join(scans)}"
        + (f" --models {' '.join(models)}" if models else "")
        + (f" --variants {' '.join(variants)}" if variants else "")
        + "`:",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "---|" * len(cols),
    ]
    for _, r in allrows[cols].iterrows():
        vals = [str(r[c]) if c in ("variant", "dataset") else f"{r[c]:.2f}" for c in cols]
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def update_section(path: Path, name: str, text: str) -> None:
    """Replace (or append) the ``<!-- ablation:name -->`` section of a Markdown file."""
    start, end = f"<!-- ablation:{name} -->", f"<!-- /ablation:{name} -->"
    block = f"{start}\n{text}{end}"
    old = path.read_text() if path.exists() else ""
    pattern = re.compile(re.escape(start) + r".*?" + re.escape(end), re.S)
    new = pattern.sub(lambda _: block, old) if pattern.search(old) else old + "\n" + block + "\n"
    path.write_text(new)


if __name__ == "__main__":
    main()
