"""Is training reproducible across thread counts and CPU instruction sets, and what does
pinning them cost?

Trains the photo U-Net of one training set (``results/datasets/NAME`` of a workflow run)
with the config's ``model`` settings (``--epochs`` of them) once per case, each in a fresh
process: 2 threads and 1 thread with PyTorch's own kernel choice (the widest instruction
set this CPU has), then the same with PyTorch's and oneDNN's kernels pinned to AVX2
(``ATEN_CPU_CAPABILITY=avx2``, ``ONEDNN_MAX_CPU_ISA=AVX2``: what any x86-64 CPU of the last
ten years runs). Prints per case the training seconds, the last epoch's validation loss and
IoU, and the largest difference of any weight from the first case's and from the first
case of the same instruction set (0 means bit-identical weights).

Usage::

    python benchmarks/bench_reproducibility.py RUN/results/datasets/dataset1 --epochs 1
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: (name, threads, pinned to AVX2)
CASES = [
    ("native-2t", 2, False),
    ("native-1t", 1, False),
    ("avx2-2t", 2, True),
    ("avx2-1t", 1, True),
]


def _train(dataset: str, out: str, threads: int, epochs: int) -> None:
    """One training in this process (the child)."""
    import yaml

    from cubeseg.segmentation.train import TrainSettings, train_model

    root = Path(__file__).resolve().parents[1]
    model = dict(yaml.safe_load((root / "config" / "config.yaml").read_text())["model"])
    model["epochs"] = epochs
    t0 = time.perf_counter()
    info = train_model(dataset, out, TrainSettings.from_config(model), threads=threads)
    last = info["history"][-1]
    print(json.dumps({"seconds": time.perf_counter() - t0, "val_loss": last["val_loss"],
                      "val_iou": last["val_iou"]}))  # fmt: skip


def _max_diff(a: str, b: str) -> float:
    import torch

    sa = torch.load(a, map_location="cpu", weights_only=True)["state_dict"]
    sb = torch.load(b, map_location="cpu", weights_only=True)["state_dict"]
    return max(float((sa[k].double() - sb[k].double()).abs().max()) for k in sa)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--epochs", type=int, default=1)
    ap.add_argument(
        "--child", nargs=3, metavar=("OUT", "THREADS", "EPOCHS"), help=argparse.SUPPRESS
    )
    args = ap.parse_args()
    if args.child:
        out, threads, epochs = args.child
        _train(str(args.dataset), out, int(threads), int(epochs))
        return
    with tempfile.TemporaryDirectory() as tmp:
        done: dict[str, str] = {}
        for name, threads, pinned in CASES:
            env = dict(os.environ, OMP_WAIT_POLICY="PASSIVE")
            if pinned:
                env.update(ATEN_CPU_CAPABILITY="avx2", ONEDNN_MAX_CPU_ISA="AVX2")
            out = str(Path(tmp) / f"{name}.pt")
            cmd = [sys.executable, __file__, str(args.dataset), "--child", out, str(threads),
                   str(args.epochs)]  # fmt: skip
            res = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            fig = json.loads(res.stdout.strip().splitlines()[-1])
            first = next(iter(done.values()), None)
            same_isa = next((p for n, p in done.items() if n.startswith(name.split("-")[0])), None)
            d0 = 0.0 if first is None else _max_diff(first, out)
            d1 = 0.0 if same_isa is None else _max_diff(same_isa, out)
            print(f"{name:10s} {fig['seconds']:7.1f} s  val_loss {fig['val_loss']:.6f}  "
                  f"val_iou {fig['val_iou']:.4f}  max |dw| vs first {d0:.3g}, vs same ISA {d1:.3g}",
                  flush=True)  # fmt: skip
            done[name] = out


if __name__ == "__main__":
    main()
