"""Seconds per self-training step: float32 against bfloat16, denormal floats flushed or not.

Takes a workflow folder where the teacher has labelled a scan (``results/models/TEACHER.pt``,
``results/faces/SCAN.zarr``, ``results/labeled/TEACHER/SCAN.laz``), builds the student as
``selftrain`` does and times ``--steps`` steps of its training loop (``train_step``, channels-last) with the default
settings (after ``--warmup`` untimed ones), in each combination of precision and flushing,
each in a fresh process so that no combination warms another's caches. Ratios are against
the first line (float32, denormals kept: PyTorch's defaults). Only the speed is measured;
``bench_selftrain.py`` measures what a precision does to the face IoU.

Usage::

    python benchmarks/bench_selftrain_step.py RUN --teacher dataset2 --scan plot2
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

CASES = [("float32", False), ("float32", True), ("bfloat16", False), ("bfloat16", True)]


def one(args: argparse.Namespace, precision: str, flush: bool) -> float:
    """Seconds per step in this process."""
    import numpy as np
    import torch

    from cubeseg.segmentation import selftrain as st

    res = args.run / "results"
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(flush)
    cfg = st.SelfTrainSettings(steps=1, precision=precision)
    model, _ = st._student(res / "models" / f"{args.teacher}.pt", cfg.channels)
    data = st._load_faces(
        [res / "faces" / f"{args.scan}.zarr"],
        [res / "labeled" / args.teacher / f"{args.scan}.laz"],
        cfg.channels,
        cfg.border_px,
    )
    model.to(memory_format=torch.channels_last).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.learning_rate)
    rng = np.random.default_rng(0)
    dtype = st.training_dtype(precision, torch.device("cpu"))
    t0 = 0.0
    for step in range(args.warmup + args.steps):
        if step == args.warmup:
            t0 = time.perf_counter()
        x, y = st._batch(data, cfg, rng)
        st.train_step(model, opt, x, y, dtype)
    return (time.perf_counter() - t0) / args.steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("run", type=Path)
    ap.add_argument("--teacher", default="dataset2")
    ap.add_argument("--scan", default="plot2")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--case", default=None, help=argparse.SUPPRESS)  # the child process
    args = ap.parse_args()
    if args.case:
        precision, flush = args.case.split(":")
        print(json.dumps(one(args, precision, flush == "1")))
        return
    import torch

    from cubeseg.segmentation.selftrain import native_bfloat16

    print(
        f"torch {torch.__version__}, {args.threads} threads, native bfloat16: "
        f"{native_bfloat16(torch.device('cpu'))}; {args.steps} steps after {args.warmup}"
    )
    print("| precision | denormals | s/step | ratio |")
    print("|---|---|---|---|")
    base = None
    for precision, flush in CASES:
        out = subprocess.run(
            [sys.executable, __file__, *sys.argv[1:], "--case", f"{precision}:{int(flush)}"],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        seconds = float(out.stdout.strip().splitlines()[-1])
        base = base or seconds
        kept = "flushed to zero" if flush else "kept"
        print(f"| {precision} | {kept} | {seconds:.3f} | {base / seconds:.2f}x |", flush=True)


if __name__ == "__main__":
    main()
