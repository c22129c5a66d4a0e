"""Benchmark of the reprojection stage (rule ``reproject``) against laspy on the same scan.

Measures, in one run, side by side, on the outputs of a real run of the workflow:

- ours: :func:`cubeseg.projection.reproject.label_scan` on one scan and one model, called with
  the settings the rule passes (read from the config files given, validated and filled with
  the schema's defaults like the workflow does), in a fresh process as Snakemake runs a job:
  the clock starts after the script's imports and covers everything the call does (reading
  the Parquet and the stores, reprojection, the 3D refinement and completion, writing the
  labelled LAZ);
- the baseline: ``laspy.read`` of the same source LAZ plus ``LasData.write`` of a copy (LAZ,
  lazrs), in a fresh process after ``import laspy``.

Both processes run in the environment the workflow gives its jobs
(:data:`cubeseg.memory.JOB_ENVIRONMENT`: numpy asks no transparent huge pages; a variable
already set is kept, so ``NUMPY_MADVISE_HUGEPAGE=1`` measures numpy's default).

Goal (issue 15): ours at most 2x the baseline at 20 M points. One untimed baseline run
warms the machine up; then each round runs both, one after the other; the best of
``--repeat`` rounds and each round's paired ratio are printed, with CPU seconds and peak
RSS (``ru_maxrss``) of every process. ``--profile`` also prints
where ours spends its time (cProfile of one extra run, cumulative, top entries), ``--steps``
the wall and CPU seconds of its steps in each round (they nest: "views and neighbours"
holds the gather and the neighbours, "refinement" its line-of-sight index).

Usage::

    .venv/bin/python benchmarks/bench_reproject.py RUN --scan plot1 --model dataset1 \\
        --configfile config/config.yaml config/paper_scale.yaml

``RUN`` is the run's working directory (the one holding ``results/``); its
``results/spherical``, ``faces``, ``predictions``, ``ground`` and ``scans`` hold the inputs.
The labelled LAZ is written to a temporary folder, never into ``RUN``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import yaml

from cubeseg.memory import JOB_ENVIRONMENT

ROOT = Path(__file__).resolve().parents[1]

_OURS = """
import functools, json, os, resource, sys, time
import cubeseg.pointcloud.refine as rf
import cubeseg.projection.reproject as rp
from cubeseg import kernels
from cubeseg.io.stores import SphericalFile
from cubeseg.projection.reproject import ReprojectSettings, label_scan
args = json.loads(sys.argv[1])
args["settings"] = ReprojectSettings.from_config(
    args.pop("reprojection"), forbid_ground=args.pop("forbid_ground"),
    refinement=args.pop("refinement"))
steps = {}
def timed(owner, name, label):  # wall and CPU seconds of each call, summed by label
    f = getattr(owner, name)
    @functools.wraps(f)
    def g(*a, **k):
        t, c = time.perf_counter(), os.times()
        try:
            return f(*a, **k)
        finally:
            c2 = os.times()
            w, u = steps.get(label, (0.0, 0.0))
            cpu = c2.user + c2.system - c.user - c.system
            steps[label] = (w + time.perf_counter() - t, u + cpu)
    setattr(owner, name, g)
if args.pop("steps"):
    for owner, name, label in [
        (SphericalFile, "read", "read the spherical Parquet"),
        (kernels, "gather", "views: gather"),
        (rp, "_borrow", "hidden points' neighbours"),
        (rp, "_reproject", "views and neighbours"),
        (rp, "read_ground", "read the ground Parquet"),
        (rf._SightIndex, "build", "refinement: line-of-sight index"),
        (rf, "refine_stems", "refinement"),
        (rf, "complete_stems", "completion"),
        (rp, "write_labeled_las", "write the labelled LAZ"),
    ]:
        timed(owner, name, label)
t, c = time.perf_counter(), os.times()
if args.pop("profile"):
    import cProfile, pstats
    cProfile.run("label_scan(**args)", "prof.out")
    pstats.Stats("prof.out").sort_stats("cumulative").print_stats(30)
else:
    label_scan(**args)
c2 = os.times()
for label, (w, u) in steps.items():
    print(f"    {label}: {w:.2f} s wall, {u:.2f} s CPU")
print(json.dumps({"s": time.perf_counter() - t, "cpu": c2.user + c2.system - c.user - c.system,
                  "rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}))
"""

_BASE = """
import json, os, resource, sys, time
import laspy
src, out = sys.argv[1], sys.argv[2]
t, c = time.perf_counter(), os.times()
las = laspy.read(src)
las.write(out)
c2 = os.times()
print(json.dumps({"s": time.perf_counter() - t, "cpu": c2.user + c2.system - c.user - c.system,
                  "rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}))
"""


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def rule_arguments(run: Path, configfiles: list[Path], scan: str, model: str) -> dict[str, Any]:
    """The arguments the ``reproject`` rule gives ``label_scan`` (workflow/rules/common.smk)."""
    from snakemake.utils import validate

    config: dict = {}
    for f in configfiles:
        config = _merge(config, yaml.safe_load(f.read_text()))
    validate(config, str(ROOT / "workflow/schemas/config.schema.yaml"))
    res = run / "results"
    if scan not in config["scans"]:
        raise SystemExit(f"no scan {scan!r} in the config; it has {', '.join(config['scans'])}")
    entry = config["scans"][scan]
    # the workflow reads a scan's path relative to its working directory (snakemake -d RUN)
    source = res / "scans" / f"{scan}.laz" if "synthetic" in entry else run / entry["path"]
    if source.suffix.lower() not in (".las", ".laz"):
        raise SystemExit(f"{source}: the baseline is laspy, so the scan must be LAS/LAZ")
    g, r = config["ground"], config["refinement"]
    use_ground = g["method"] != "none" and (g["forbid_stem"] or r["enabled"])
    return {
        "spherical_parquet": str(res / "spherical" / f"{scan}.parquet"),
        "faces_zarr": str(res / "faces" / f"{scan}.zarr"),
        "predictions_zarr": str(res / "predictions" / model / f"{scan}.zarr"),
        "scan_path": str(source),
        "scan_index": entry.get("scan_index"),
        "ground_parquet": str(res / "ground" / f"{scan}.parquet") if use_ground else None,
        "forbid_ground": bool(g["forbid_stem"]),
        "refinement": {k: v for k, v in r.items() if k != "enabled"} if r["enabled"] else None,
        "reprojection": dict(config["reprojection"]),
    }


def _run(code: str, *argv: str, cwd: Path) -> dict:
    # both processes in the environment the workflow gives its jobs (JOB_ENVIRONMENT)
    env = {**JOB_ENVIRONMENT, **os.environ}
    out = subprocess.run(
        [sys.executable, "-c", code, *argv], cwd=cwd, capture_output=True, text=True, env=env
    )
    if out.returncode != 0:
        raise SystemExit(f"benchmark process failed:\n{out.stderr[-3000:]}")
    *text, last = out.stdout.rstrip().splitlines() or [""]
    if text:
        print("\n".join(text))
    return json.loads(last)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path, help="the run's working directory (holds results/)")
    ap.add_argument("--scan", default="plot1")
    ap.add_argument("--model", default="dataset1")
    ap.add_argument("--configfile", type=Path, nargs="+", default=[ROOT / "config/config.yaml"])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--profile", action="store_true", help="cProfile one more run of ours")
    ap.add_argument("--steps", action="store_true",
                    help="print the wall and CPU seconds of ours' steps in each round")  # fmt: skip
    args = ap.parse_args()
    kwargs = rule_arguments(args.run.resolve(), args.configfile, args.scan, args.model)
    import laspy

    n = laspy.open(kwargs["scan_path"]).header.point_count
    mode = kwargs["reprojection"]["mode"]
    print(f"{args.scan} / {args.model}: {n:,} points, mode {mode}, refinement "
          f"{'on' if kwargs['refinement'] else 'off'}; load {os.getloadavg()[0]:.1f}")  # fmt: skip
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_reproject_") as tmp:
        work = Path(tmp)
        # untimed: the first process after a pause is the slowest (a first baseline took up to
        # 1.8x as long, when numpy still asked for huge pages)
        _run(_BASE, kwargs["scan_path"], str(work / "copy.laz"), cwd=work)
        (work / "copy.laz").unlink()
        for _ in range(args.repeat):
            base = _run(_BASE, kwargs["scan_path"], str(work / "copy.laz"), cwd=work)
            (work / "copy.laz").unlink()
            ours = _run(
                _OURS,
                json.dumps({**kwargs, "out_path": str(work / "out.laz"), "profile": False,
                            "steps": args.steps}),
                cwd=work,
            )  # fmt: skip
            (work / "out.laz").unlink()
            rows.append((ours, base))
            print(f"  round: ours {ours['s']:.2f} s (CPU {ours['cpu']:.2f} s, {ours['rss_gb']:.2f} "
                  f"GB) vs laspy read+write {base['s']:.2f} s (CPU {base['cpu']:.2f} s, "
                  f"{base['rss_gb']:.2f} GB): {ours['s'] / base['s']:.2f}x")  # fmt: skip
        if args.profile:
            _run(_OURS, json.dumps({**kwargs, "out_path": str(work / "out.laz"), "profile": True,
                                    "steps": False}),
                 cwd=work)  # fmt: skip
    best_o = min(o["s"] for o, _ in rows)
    best_b = min(b["s"] for _, b in rows)
    paired = sorted(o["s"] / b["s"] for o, b in rows)
    print(f"best of {len(rows)}: ours {best_o:.2f} s vs laspy read+write {best_b:.2f} s: "
          f"{best_o / best_b:.2f}x (goal <= 2x); paired ratios "
          f"{', '.join(f'{r:.2f}' for r in paired)}, median {paired[len(paired) // 2]:.2f}; "
          f"peak RSS ours {max(o['rss_gb'] for o, _ in rows):.2f} GB, laspy "
          f"{max(b['rss_gb'] for _, b in rows):.2f} GB; "
          f"{n / 1e6:.1f} M points: {best_o / (n / 1e6):.2f} s per million")  # fmt: skip


if __name__ == "__main__":
    main()
