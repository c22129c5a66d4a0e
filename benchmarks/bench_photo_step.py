"""Seconds per training step of the photo networks: float32 against bfloat16 (``model.precision``).

Builds the default config's U-Net (resnet18, decoder ``128, 64, 32, 16, 8``, from scratch)
and times ``--steps`` Adam steps on random batches of ``--batch-size`` images of
``--size`` pixels (after ``--warmup`` untimed ones), as ``train_model`` takes them: float32
in the default layout, float32 channels-last, and the forward pass autocast to bfloat16
channels-last. Each case runs in a fresh process; ratios are against the first line.
Only the speed is measured: what the precision does to the networks is a run of the
workflow with ``model.precision`` set.

Usage::

    python benchmarks/bench_photo_step.py [--threads 2] [--size 128]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

CASES = ["float32", "float32 channels-last", "bfloat16 channels-last"]


def one(args: argparse.Namespace, case: str) -> float:
    """Seconds per step in this process."""
    import torch

    from cubeseg.segmentation.model import create_model
    from cubeseg.segmentation.train import dice_bce_loss

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = create_model("resnet18", None, (128, 64, 32, 16, 8))
    last = "channels-last" in case
    low = case.startswith("bfloat16")
    if last:
        model = model.to(memory_format=torch.channels_last)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    x = torch.rand(args.batch_size, 3, args.size, args.size)
    y = (torch.rand(args.batch_size, 1, args.size, args.size) > 0.5).float()
    if last:
        x = x.contiguous(memory_format=torch.channels_last)
    t0 = 0.0
    for step in range(args.warmup + args.steps):
        if step == args.warmup:
            t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=low):
            logits = model(x)
        loss = dice_bce_loss(logits.float(), y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return (time.perf_counter() - t0) / args.steps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--size", type=int, default=128, help="the default model.train_size")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--case", default=None, help=argparse.SUPPRESS)  # the child process
    args = ap.parse_args()
    if args.case:
        print(json.dumps(one(args, args.case)))
        return
    import torch

    from cubeseg.segmentation.model import native_bfloat16

    print(
        f"torch {torch.__version__}, {args.threads} threads, native bfloat16: "
        f"{native_bfloat16(torch.device('cpu'))}; {args.batch_size} images of {args.size} px, "
        f"{args.steps} steps after {args.warmup}"
    )
    print("| steps | s/step | ratio |")
    print("|---|---|---|")
    base = None
    for case in CASES:
        out = subprocess.run(
            [sys.executable, __file__, *sys.argv[1:], "--case", case],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        seconds = float(out.stdout.strip().splitlines()[-1])
        base = base or seconds
        print(f"| {case} | {seconds:.3f} | {base / seconds:.2f}x |", flush=True)


if __name__ == "__main__":
    main()
