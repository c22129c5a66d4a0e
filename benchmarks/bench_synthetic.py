"""Timings and peak memory of the synthetic scanner and camera.

Each case runs in its own child process (so its peak RSS is its own) after a warm-up
that loads the cached numba kernels. Printed: wall time, the part of it spent rendering
the scanner camera's shots, rays (or pixels) per second,
points written, child peak RSS, and the time relative to the coarse 0.5 deg scan
measured in the same run.

Usage::

    python benchmarks/bench_synthetic.py            # 0.5, 0.1, 0.04 deg scans + 150 photos
    python benchmarks/bench_synthetic.py --quick    # 0.5, 0.1 deg scans + 20 photos
    python benchmarks/bench_synthetic.py --threads 2
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _child(case: str, threads: int, out_dir: str) -> None:
    from cubeseg.synthetic import write_synthetic_photos, write_synthetic_scan

    # Warm-up: load (or compile) the kernels outside the timed part.
    write_synthetic_scan(Path(out_dir) / "warm.laz", seed=0, angular_step_deg=2.0, threads=threads)
    write_synthetic_photos(Path(out_dir) / "warm", seed=0, count=1, width=32, height=32)
    t0 = time.perf_counter()
    if case.startswith("scan"):
        step = float(case.split(":")[1])
        s = write_synthetic_scan(
            Path(out_dir) / "scan.laz", seed=1, angular_step_deg=step, threads=threads
        )
        work, points = s["n_rays"], s["n_points"]
        camera = s.get("camera_seconds", 0.0)
    else:
        count = int(case.split(":")[1])
        s = write_synthetic_photos(
            Path(out_dir) / "photos", seed=1000, count=count, threads=threads
        )
        work, points = count * 640 * 480, count
        camera = 0.0
    seconds = time.perf_counter() - t0
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps({"case": case, "seconds": seconds, "work": work, "points": points,
                      "rss_mb": rss_mb, "camera_s": camera}))  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="skip the 0.04 deg scan, 20 photos")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.child, args.threads, args.out)
        return
    cases = ["scan:0.5", "scan:0.1"]
    if not args.quick:
        cases.append("scan:0.04")
    cases.append("photos:20" if args.quick else "photos:150")
    base = None
    print(
        f"{'case':<12}{'seconds':>9}{'camera s':>10}{'x coarse':>10}{'Mrays/s':>9}"
        f"{'points':>12}{'peak MB':>9}"
    )
    for case in cases:
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [sys.executable, __file__, "--child", case, "--out", tmp]
            cmd += ["--threads", str(args.threads)]
            res = subprocess.run(cmd, capture_output=True, text=True, check=True)
        r = json.loads(res.stdout.strip().splitlines()[-1])
        base = base or r["seconds"]
        print(
            f"{case:<12}{r['seconds']:>9.1f}{r['camera_s']:>10.1f}{r['seconds'] / base:>10.1f}"
            f"{r['work'] / r['seconds'] / 1e6:>9.2f}{r['points']:>12,}{r['rss_mb']:>9.0f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
