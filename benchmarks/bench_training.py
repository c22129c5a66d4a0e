"""Training and inference cost of the stem U-Net on this machine.

Measures, through the library (cubeseg.segmentation.train.train_model, cubeseg.segmentation.infer.predict_images):

* seconds per training image per epoch (forward + backward + Adam step) at a
  given train size, for several encoder/decoder settings, the first one being
  the baseline (the config default: resnet18, decoder 256-128-64-32-16, 224,
  batch 8); the paper's vgg16 U-Net is the second;
* the per-epoch and whole-training time extrapolated to the demo's two training
  sets (150 photos; 900 = 150 x 6 augmented), with val_fraction 0.1 (15 held-out
  photos, validated on their 15 originals);
* inference seconds per 512 x 512 face, native and resized to 224.

Timings on a shared machine are noisy: run it when the machine is quiet, and
compare ratios within one run. Example::

    .venv/bin/python benchmarks/bench_training.py --threads 2 --images 32
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # idle threads sleep: CPU time = work

import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image  # noqa: E402

from cubeseg.segmentation.dataset import build_dataset  # noqa: E402
from cubeseg.segmentation.infer import predict_images  # noqa: E402
from cubeseg.segmentation.model import create_model  # noqa: E402
from cubeseg.segmentation.train import TrainSettings, train_model  # noqa: E402

WIDE = [256, 128, 64, 32, 16]
SLIM = [128, 64, 32, 16, 8]
CONFIGS: dict[str, dict] = {
    "default": {"encoder": "resnet18", "decoder_channels": WIDE, "train_size": 224},
    "paper-vgg16": {"encoder": "vgg16", "decoder_channels": WIDE, "train_size": 224},
    "resnet18@160": {"encoder": "resnet18", "decoder_channels": WIDE, "train_size": 160},
    "resnet18@128": {"encoder": "resnet18", "decoder_channels": WIDE, "train_size": 128},
    "resnet18-slim@128": {"encoder": "resnet18", "decoder_channels": SLIM, "train_size": 128},
    "mobilenet_v2-slim@128": {
        "encoder": "mobilenet_v2",
        "decoder_channels": SLIM,
        "train_size": 128,
    },
}


def _photos(root: Path, n: int, size: int, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir(parents=True)
    cols = np.arange(size)[None, :]
    rows = np.arange(size)[:, None]
    for i in range(n):
        img = np.array([70, 110, 60.0]) + rng.normal(0, 18, (size, size, 3))
        mask = np.zeros((size, size), bool)
        for _ in range(3):
            cx, w = rng.uniform(0.1, 0.9) * size, rng.uniform(0.05, 0.15) * size
            bar = np.abs(cols - cx) <= w * (0.4 + 0.6 * rows / size) / 2
            mask |= bar
            img[bar] = np.array([120, 75, 40.0]) + rng.normal(0, 10, (int(bar.sum()), 3))
        Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(
            root / "images" / f"{i:03d}.png"
        )
        Image.fromarray(mask.astype(np.uint8) * 255).save(root / "masks" / f"{i:03d}.png")
    return root


class _EpochClock(logging.Handler):
    """Records process CPU time at each of train_model's per-epoch log lines."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.marks: list[float] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.getMessage().startswith("epoch "):
            self.marks.append(time.process_time())


def _eval_seconds_per_image(cfg: dict, batch: int, reps: int = 2) -> tuple[float, float]:
    model = create_model(cfg["encoder"], None, cfg["decoder_channels"]).eval()
    x = torch.zeros(batch, 3, cfg["train_size"], cfg["train_size"])
    with torch.no_grad():
        model(x)
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(reps):
            model(x)
    return (time.perf_counter() - t0) / (reps * batch), (time.process_time() - c0) / (reps * batch)


def _infer_seconds_per_face(cfg: dict, face: int, size: str, reps: int) -> tuple[float, float]:
    model = create_model(cfg["encoder"], None, cfg["decoder_channels"]).eval()
    rgb = np.random.default_rng(0).integers(0, 256, (1, face, face, 3), dtype=np.uint8)
    predict_images(model, rgb, size=size, train_size=cfg["train_size"])
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(reps):
        predict_images(model, rgb, size=size, train_size=cfg["train_size"])
    return (time.perf_counter() - t0) / reps, (time.process_time() - c0) / reps


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--images", type=int, default=32, help="training images per measured config")
    ap.add_argument("--vgg-images", type=int, default=16, help="training images for vgg16")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--epochs", type=int, default=2, help="epochs run (the first is not timed)")
    ap.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    ap.add_argument("--face", type=int, default=512)
    ap.add_argument("--infer-reps", type=int, default=2)
    ap.add_argument("--demo-epochs", type=int, default=4, help="epochs of the extrapolated demo")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), batch {args.batch_size}"
    )
    print("wall = seconds on this (possibly shared) machine; cpu = process CPU seconds, "
          f"cpu/{args.threads} ~ wall on {args.threads} free cores")  # fmt: skip

    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.configs:
            cfg = CONFIGS[name]
            n = args.vgg_images if "vgg" in cfg["encoder"] else args.images
            root = Path(tmp) / name
            build_dataset(_photos(root / "photos", n, cfg["train_size"]), root / "ds")
            clock = _EpochClock()
            train_log = logging.getLogger("cubeseg.segmentation.train")
            train_log.setLevel(logging.INFO)
            train_log.propagate = False
            train_log.addHandler(clock)
            r = train_model(
                root / "ds",
                root / "m.pt",
                TrainSettings(
                    **cfg, epochs=args.epochs, batch_size=args.batch_size, val_fraction=0.0
                ),
                threads=args.threads,
            )
            train_log.removeHandler(clock)
            cpu_img = (clock.marks[-1] - clock.marks[0]) / ((len(clock.marks) - 1) * n)
            wall_img = min(h["seconds"] for h in r["history"][1:] or r["history"]) / n
            results[name] = {
                "train": (wall_img, cpu_img),
                "val": _eval_seconds_per_image(cfg, args.batch_size),
                "native": _infer_seconds_per_face(cfg, args.face, "native", args.infer_reps),
                "small": _infer_seconds_per_face(cfg, args.face, "train", args.infer_reps),
            }
            print(f"  measured {name}: {n} images, {r['history'][-1]['seconds']:.1f} s last epoch")

    base = results[args.configs[0]]["train"]
    e = args.demo_epochs
    print(f"\nper training image (forward + backward + Adam), batch {args.batch_size}; demo = "
          f"{e} epochs on 150 (135 train + 15 val) and {e} on 900 (810 + 15 val) images")  # fmt: skip
    hdr = (f"{'config':22s} {'size':>4s} {'wall s/img':>10s} {'cpu s/img':>9s} {'ratio':>5s} "
           f"{'epoch150':>8s} {'epoch900':>8s} {'demo total':>10s}")  # fmt: skip
    print(hdr + "   (epoch/demo columns: seconds on 2 free cores, from cpu/threads)")
    for name, r in results.items():
        (tw, tc), (_, vc) = r["train"], r["val"]
        t, v = tc / args.threads, vc / args.threads
        ep150, ep900 = 135 * t + 15 * v, 810 * t + 15 * v
        print(f"{name:22s} {CONFIGS[name]['train_size']:4d} {tw:10.3f} {tc:9.3f} "
              f"{tc / base[1]:5.2f} {ep150:8.1f} {ep900:8.1f} {e * (ep150 + ep900):10.1f}")  # fmt: skip
    print(f"\ninference per {args.face}x{args.face} face (batch 1): wall / cpu seconds")
    for name, r in results.items():
        (nw, nc), (sw, sc) = r["native"], r["small"]
        print(f"{name:22s} native {nw:6.3f} / {nc:6.3f}   at {CONFIGS[name]['train_size']:3d} "
              f"{sw:6.3f} / {sc:6.3f}   (native/train cpu ratio {nc / sc:5.1f})")  # fmt: skip


if __name__ == "__main__":
    main()
