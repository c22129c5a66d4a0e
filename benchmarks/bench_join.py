"""Memory and time of the refinement's joining of stem pieces, in blocks and all at once.

:func:`cubeseg.pointcloud.refine._join_pieces` tests every pair of joinable pieces (each
one's centroid against the other's axis) in blocks of rows of ``_PAIRS`` pairs. Here it
runs on ``--pieces`` random upright pieces over a plot of ``--extent`` m (seeded), each
case in a fresh process (``multiprocessing`` spawn), once with the blocks of the library
and once with every pair in one block (``_PAIRS`` set to the square of the pieces: how the
joining ran before the blocks). Printed per case: the groups' joined count, the wall
seconds and the peak RSS of the child process above its RSS before the call.

Usage::

    .venv/bin/python benchmarks/bench_join.py --pieces 6000 25000 --whole-up-to 6000
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import time


def _case(pieces: int, extent: float, whole: bool, seed: int, out: mp.Queue) -> None:
    import numpy as np

    from cubeseg.pointcloud import refine

    rng = np.random.default_rng(seed)
    half = extent / 2
    c = np.column_stack(
        [
            rng.uniform(-half, half, pieces),
            rng.uniform(-half, half, pieces),
            rng.uniform(0, 15, pieces),
        ]
    )
    a = rng.normal([0, 0, 1], [0.2, 0.2, 0.05], (pieces, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    if whole:
        refine._PAIRS = pieces * pieces
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t = time.perf_counter()
    _, joined = refine._join_pieces({"centroid": c, "axis": a}, np.ones(pieces, bool), 0.5)
    seconds = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out.put((joined, seconds, (peak - before) / 1024))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--pieces", type=int, nargs="+", default=[6000, 25000])
    ap.add_argument("--whole-up-to", type=int, default=6000,
                    help="run the all-at-once case only up to this many pieces (its memory "
                         "grows with their square: about 47 bytes per pair, 29 GB for 25,000)")  # fmt: skip
    ap.add_argument("--extent", type=float, default=100.0)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    ctx = mp.get_context("spawn")
    print("| pieces | joining | joined | seconds | peak RSS above the start (MB) |")
    print("|---|---|---|---|---|")
    for n in args.pieces:
        for whole in (False, True):
            if whole and n > args.whole_up_to:
                continue
            q = ctx.Queue()
            p = ctx.Process(target=_case, args=(n, args.extent, whole, args.seed, q))
            p.start()
            joined, seconds, mb = q.get()
            p.join()
            name = "all pairs at once" if whole else "in blocks (the library)"
            print(f"| {n} | {name} | {joined} | {seconds:.2f} | {mb:.0f} |")


if __name__ == "__main__":
    main()
