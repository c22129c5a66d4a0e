"""Held-out self-training as the workflow runs it, the network alone: every scan labelled by a
checkpoint trained on the other scans' pseudo-labels, scored by its face IoU.

Takes a workflow folder where ``snakemake -c2 results/metrics.csv`` has run (its
``results/faces``, ``results/labeled/MODEL`` and ``results/models``), trains one
checkpoint per scan with :func:`cubeseg.segmentation.selftrain.train_selftrain` and the
config's default recipe (``--set key=value`` changes it), and prints the face IoU of
every face of the held-out scan against the truth (``gt_mask``, read only to score), as
the evaluation computes it. ``--labels`` names the models whose labelled scans make the
pseudo-labels: one model's labels, or several that must agree (a pixel where they
disagree is ignored; ``selftrain.agree_with``). ``--pseudo`` prints only the IoU of the
pseudo-labels themselves against the truth, no training.

    python benchmarks/bench_selftrain_heldout.py RUN --scans val101 val102 val103 val104 \\
        --labels dataset2 dataset1

With the default recipe, ``--labels dataset2 dataset1`` and the seed of the config,
the checkpoints are those of the workflow's ``selftrain`` jobs (same code, same threads).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_selftrain import _number_or_text, face_ious, pseudo_ious

from cubeseg.segmentation.selftrain import SelfTrainSettings, train_selftrain


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--scans", nargs="+", required=True)
    ap.add_argument("--teacher", default="dataset2", help="the checkpoint the student starts from")
    ap.add_argument("--labels", nargs="+", default=["dataset2"])
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    ap.add_argument("--threads", type=int, default=1, help="1: as the selftrain rule")
    ap.add_argument("--pseudo", action="store_true", help="only the pseudo-labels' IoU")
    ap.add_argument("--keep", type=Path, default=None, help="folder for the checkpoints")
    args = ap.parse_args()
    res = args.run / "results"
    settings = {k: v for k, v in vars(SelfTrainSettings()).items()}
    for item in args.set:
        key, _, value = item.partition("=")
        if key == "channels":
            settings[key] = value.split("+")
        elif "+" in value:  # a list: zoom=0.67+1.5
            settings[key] = [_number_or_text(v) for v in value.split("+")]
        else:
            settings[key] = _number_or_text(value)
    scores: list[float] = []
    for scan in args.scans:
        faces = res / "faces" / f"{scan}.zarr"
        if args.pseudo:
            ious = pseudo_ious([res / "labeled" / m / f"{scan}.laz" for m in args.labels], faces)
            scores += ious
            print(scan, " ".join(f"{i:.3f}" for i in ious), flush=True)
            continue
        others = [s for s in args.scans if s != scan]
        folder = args.keep or Path(tempfile.mkdtemp())
        folder.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        train_selftrain(
            res / "models" / f"{args.teacher}.pt",
            [res / "faces" / f"{s}.zarr" for s in others],
            [[res / "labeled" / m / f"{s}.laz" for m in args.labels] for s in others],
            folder / f"{scan}.pt",
            settings=settings,
            name="bench",
            label_faces=[faces],
            threads=args.threads,
        )
        ious = face_ious(folder / f"{scan}.pt", faces)
        scores += ious
        print(scan, " ".join(f"{i:.3f}" for i in ious), f"({time.perf_counter() - t0:.0f} s)",
              flush=True)  # fmt: skip
    what = "pseudo-labels" if args.pseudo else f"student of {args.teacher}"
    print(f"{what}, labels {'+'.join(args.labels)} {' '.join(args.set)}: "
          f"mean {np.nanmean(scores):.3f} min {np.nanmin(scores):.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
