"""One cube face of a finished run, before and after the 3D steps, against the truth.

Three panels side by side: the face's colours; the network's own labels (stem
probability >= 0.5 on the face, which the paper's pixel reprojection gives every point of
the pixel); and the final labels of the labelled LAZ (``stem_label`` of each pixel's
nearest point, after the ground rule, the refinement and the completion). Green: stem in
both the labels and the truth (``gt_mask``); red: labelled stem, not stem in the truth;
blue: stem in the truth, not labelled. Prints the pixel counts.

Usage::

    python benchmarks/overlay_before_after.py RUN_DIR MODEL SCAN FACE_INDEX OUT.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import laspy
import numpy as np
import zarr
from PIL import Image


def _paint(rgb: np.ndarray, label: np.ndarray, truth: np.ndarray) -> np.ndarray:
    out = rgb.astype(np.float32) * 0.6
    out[label & truth] = (40, 220, 40)
    out[label & ~truth] = (230, 40, 40)
    out[~label & truth] = (40, 120, 255)
    return out.astype(np.uint8)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("model")
    ap.add_argument("scan")
    ap.add_argument("face", type=int, help="face index in the store (0 = its first face)")
    ap.add_argument("out", type=Path)
    args = ap.parse_args()
    res = args.run_dir / "results"
    faces = zarr.open_group(str(res / "faces" / f"{args.scan}.zarr"), mode="r")
    rgb = faces["rgb"][0, args.face]
    idx = faces["point_index"][0, args.face]
    truth = faces["gt_mask"][0, args.face] > 0
    prob = zarr.open_group(str(res / "predictions" / args.model / f"{args.scan}.zarr"), mode="r")
    before = np.nan_to_num(prob["prob"][0, args.face]) >= 0.5
    labels = np.asarray(laspy.read(res / "labeled" / args.model / f"{args.scan}.laz")["stem_label"])
    seen = idx >= 0
    after = np.zeros(idx.shape, dtype=bool)
    after[seen] = labels[idx[seen]] == 1
    panels = [rgb, _paint(rgb, before, truth), _paint(rgb, after, truth)]
    Image.fromarray(np.concatenate(panels, axis=1)).quantize(64).save(args.out)
    for name, lab in (("before", before), ("after", after)):
        print(
            f"{name}: TP {int((lab & truth).sum())}, FP {int((lab & ~truth).sum())}, "
            f"FN {int((~lab & truth & seen).sum())} pixels"
        )


if __name__ == "__main__":
    main()
