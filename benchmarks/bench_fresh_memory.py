"""What a first touch of fresh memory costs, with numpy's transparent huge pages and without.

Each round starts two fresh processes, one with ``NUMPY_MADVISE_HUGEPAGE=1`` (numpy's default
on Linux: ``madvise(MADV_HUGEPAGE)`` on every array of 4 MB and more) and one with ``0``
(:data:`cubeseg.memory.JOB_ENVIRONMENT`, what the workflow gives its jobs). Each fills a new
array of ``--gb`` GB (``numpy.ones``: every page touched once), then fills it again (pages
already there), and prints both times, the kernel's transparent huge page settings, and
what ``/proc/vmstat`` counted meanwhile: ``thp_fault_alloc`` (faults served with a huge
page) and ``compact_stall`` (faults that waited for the kernel to compact memory).
``--pause`` seconds pass between rounds, as between the jobs of a run.

Usage::

    .venv/bin/python benchmarks/bench_fresh_memory.py --gb 2 --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

_CHILD = """
import json, sys, time
import numpy as np
from numpy._core import multiarray
n = int(float(sys.argv[1]) * 2**30) // 8
t = time.perf_counter(); a = np.ones(n); first = time.perf_counter() - t
t = time.perf_counter(); a[:] = 2.0; again = time.perf_counter() - t
print(json.dumps({"huge_pages": bool(multiarray._get_madvise_hugepage()), "first": first,
                  "again": again}))
"""


def _vmstat() -> dict[str, int]:
    """The counters of ``/proc/vmstat`` this script reports (empty where there is none)."""
    try:
        lines = Path("/proc/vmstat").read_text().splitlines()
    except OSError:
        return {}
    pairs = (line.split() for line in lines)
    return {k: int(v) for k, v in pairs if k in ("thp_fault_alloc", "compact_stall")}


def _setting(name: str) -> str:
    try:
        return Path(f"/sys/kernel/mm/transparent_hugepage/{name}").read_text().strip()
    except OSError:
        return "(not available)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--gb", type=float, default=2.0, help="size of the array (GB)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--pause", type=float, default=10.0, help="seconds between rounds")
    args = ap.parse_args()
    print(f"transparent_hugepage: enabled {_setting('enabled')}; defrag {_setting('defrag')}")
    for r in range(args.rounds):
        if r:
            time.sleep(args.pause)
        for value in ("1", "0"):
            before = _vmstat()
            env = {**os.environ, "NUMPY_MADVISE_HUGEPAGE": value}
            out = subprocess.run(
                [sys.executable, "-c", _CHILD, str(args.gb)],
                env=env,
                capture_output=True,
                text=True,
                check=True,
            )
            res = json.loads(out.stdout)
            after = _vmstat()
            counts = ", ".join(f"{k} +{after[k] - before[k]}" for k in sorted(before))
            print(
                f"round {r + 1}, NUMPY_MADVISE_HUGEPAGE={value} (huge pages "
                f"{'asked' if res['huge_pages'] else 'not asked'}): {args.gb:g} GB filled fresh "
                f"in {res['first']:.2f} s, again in {res['again']:.2f} s; {counts or '-'}"
            )


if __name__ == "__main__":
    main()
