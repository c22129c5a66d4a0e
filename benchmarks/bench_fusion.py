"""The fusion rule of a plot of several stations, measured (docs/plots.md).

For each plot and model of a finished multi-station run, the stations' labelled LAZ are
fused again with each ``fusion.voxel_m`` given (0: each point keeps its own station's
probability) and scored as the workflow scores the plot (``evaluation.plot_range_m`` 20 m
around the plot centre). Prints one row per (model, plot, voxel); nothing is asserted.

    .venv/bin/python benchmarks/bench_fusion.py /tmp/vrun --plots vplot1 vplot2 \\
        --models dataset2_self dataset2 --voxels 0 0.05 0.1
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import yaml

from cubeseg.evaluation.evaluate import EvalSettings, evaluate_scan
from cubeseg.projection.fuse import PlotSettings, label_plot


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path, help="the working directory of a finished run")
    ap.add_argument("--config", type=Path, default=None, help="its config (default: multistation)")
    ap.add_argument("--plots", nargs="+", required=True)
    ap.add_argument("--models", nargs="+", default=["dataset2_self"])
    ap.add_argument("--voxels", nargs="+", type=float, default=[0.0, 0.05])
    ap.add_argument("--range", type=float, default=20.0, help="evaluation.plot_range_m")
    a = ap.parse_args()
    cfg = yaml.safe_load((a.config or Path("config/multistation.yaml")).read_text())
    refinement = {k: v for k, v in (cfg.get("refinement") or {}).items() if k != "enabled"}
    res = a.run / "results"
    print("model,plot,voxel_m,trees,tp,fp,fn,strict_fp,recall,strict_f1,point_iou,changed")
    with tempfile.TemporaryDirectory() as tmp:
        for plot in a.plots:
            stations = sorted(p.stem for p in (res / "scans").glob(f"{plot}_*.laz"))
            for model in a.models:
                for voxel in a.voxels:
                    out = Path(tmp) / f"{model}_{plot}_{voxel}.laz"
                    counts = label_plot(
                        stations,
                        [res / "labeled" / model / f"{s}.laz" for s in stations],
                        [res / "spherical" / f"{s}.parquet" for s in stations],
                        out,
                        PlotSettings(
                            voxel_m=voxel, refinement=refinement, las_classes={"enabled": True}
                        ),  # fmt: skip
                        grounds=[res / "ground" / f"{s}.parquet" for s in stations],
                    )
                    row, _ = evaluate_scan(
                        out, None, None, EvalSettings(detection_range_m=a.range),
                        dataset=model, scan=plot,
                    )  # fmt: skip
                    print(
                        f"{model},{plot},{voxel},{row['trees']},{row['tp']},{row['fp']},"
                        f"{row['fn']},{row['strict_fp']},{row['recall']:.3f},"
                        f"{row['strict_f1']:.3f},{row['point_iou']:.3f},{counts['n_changed']}",
                        flush=True,
                    )


if __name__ == "__main__":
    main()
