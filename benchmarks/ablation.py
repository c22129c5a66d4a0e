"""Ablation of the steps after the network, on the outputs of a finished run.

Takes a workflow folder where ``snakemake -c2 results/metrics.csv`` has run (its
``results/spherical``, ``faces``, ``models``, ``predictions`` and the synthetic scans) and
re-labels and re-scores every (model, scan) pair under each variant, in a scratch folder:

* ``paper``: the paper's pixel reprojection (every point of a pixel takes its label), no
  ground;
* ``depth``: depth-tested reprojection (ours), no ground;
* ``depth+ground``: and ground points (CSF) are never stem (``ground.forbid_stem``);
* ``depth+ground+refine``: and stem instances are checked in 3D (``refinement``,
  without ``complete``);
* ``depth+ground+refine+complete``: and the kept stems' missed points are labelled (the
  default configuration);
* ``depth+ground+refine+complete+mask``: and ground pixels are black before inference
  (``ground.mask_faces``; networks only, the colour baseline is skipped).

Printed: one Markdown table, a row per (variant, model) over all the run's scans, with
recall, F1, strict F1, point IoU and the partial share of TPs (FPs counted within the
detection range; ``paper_f1`` is the paper's rule). The CSV of every row is written to
``--out``.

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

import pandas as pd

from cubeseg.evaluate import evaluate_scan, write_tables
from cubeseg.ground import write_ground
from cubeseg.infer import predict_faces
from cubeseg.refine import REFINE_DEFAULTS
from cubeseg.reproject import label_scan

VARIANTS = (
    "paper",
    "depth",
    "depth+ground",
    "depth+ground+refine",
    "depth+ground+refine+complete",
    "depth+ground+refine+complete+mask",
)


def run(run_dir: Path, scans: list[str], models: list[str], scratch: Path) -> pd.DataFrame:
    res = run_dir / "results"
    rows = []
    for scan in scans:
        parquet = res / "spherical" / f"{scan}.parquet"
        faces = res / "faces" / f"{scan}.zarr"
        laz = res / "scans" / f"{scan}.laz"
        ground = scratch / "ground" / f"{scan}.parquet"
        write_ground(parquet, ground)
        for model in models:
            pred = res / "predictions" / model / f"{scan}.zarr"
            for variant in VARIANTS:
                if variant.endswith("mask"):
                    if model == "color_baseline":
                        continue
                    pred_v = scratch / variant / model / f"{scan}.zarr"
                    predict_faces(
                        res / "models" / f"{model}.pt", faces, pred_v, threads=2,
                        ground_parquet=ground,
                    )  # fmt: skip
                else:
                    pred_v = pred
                out = scratch / variant / model / f"{scan}.laz"
                out.parent.mkdir(parents=True, exist_ok=True)
                label_scan(
                    parquet, faces, pred_v, laz, out,
                    mode="pixel" if variant == "paper" else "depth",
                    ground_parquet=ground if "ground" in variant else None,
                    refinement=(
                        {**REFINE_DEFAULTS, "complete": "complete" in variant}
                        if "refine" in variant
                        else None
                    ),
                )  # fmt: skip
                row, images = evaluate_scan(out, faces, pred_v, dataset=model, scan=scan)
                rows.append((variant, row, images))
    tables = []
    for variant in VARIANTS:
        sel = [(r, i) for v, r, i in rows if v == variant]
        if not sel:
            continue
        m = write_tables(sel, scratch / f"{variant}.csv", scratch / f"{variant}.images.csv")
        m.insert(0, "variant", variant)
        tables.append(m)
    return pd.concat(tables, ignore_index=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--scans", nargs="+", required=True)
    ap.add_argument("--models", nargs="+", default=["dataset1", "dataset2", "color_baseline"])
    ap.add_argument("--out", type=Path, default=None, help="CSV of every row")
    ap.add_argument("--markdown", type=Path, default=None, help="Markdown file to update")
    ap.add_argument("--section", default="results", help="section name in --markdown")
    ap.add_argument("--run-label", default=None, help="how the table names RUN_DIR")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    with tempfile.TemporaryDirectory() as tmp:
        table = run(args.run_dir, args.scans, args.models, Path(tmp))
    if args.out:
        table.to_csv(args.out, index=False)
    text = markdown_table(table, args.scans, args.run_label or str(args.run_dir))
    print(text)
    if args.markdown:
        update_section(args.markdown, args.section, text)


def markdown_table(table: pd.DataFrame, scans: list[str], run_dir: str) -> str:
    """The ``all`` rows of every (variant, model) as a Markdown table."""
    allrows = table[table["scan"] == "all"].copy()
    allrows["partial_share"] = allrows["partial"] / allrows["tp"].where(allrows["tp"] > 0)
    cols = ["variant", "dataset", "recall", "f1", "strict_f1", "point_iou", "partial_share",
            "paper_f1"]  # fmt: skip
    lines = [
        f"Scans {', '.join(scans)} of {run_dir}, {datetime.date.today().isoformat()}, "
        f"`python benchmarks/ablation.py RUN_DIR --scans {' '.join(scans)}`:",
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
