"""Benchmark of the cube-map projection stage (cubeseg.projection.cubemap).

Measures, in one run, on a synthetic TLS-like scan built in memory (a 360 x 100 degree
range-image grid in scan order, ranges 2-60 m, colour):

(a) ``project_to_faces`` + ``rasterize_nearest`` (compiled kernels) against the common numpy method
    (vectorised face/pixel, argsort by range descending, ``img[pix] = idx`` last write wins),
    default 4 faces of 512 x 512; goal >= 10x.
(b) LAZ -> spherical Parquet -> Faces Zarr (``cubeseg.projection.spherical.write_spherical`` then
    ``cubeseg.projection.cubemap.write_faces``) against ``laspy.read`` of the same LAZ alone; goal <= 1.5x.
(c) peak RSS of (b) in a fresh subprocess (``ru_maxrss``); goal <= 3 GB.

Usage::

    .venv/bin/python benchmarks/bench_projection.py            # 20 M points
    .venv/bin/python benchmarks/bench_projection.py --quick    # 2 M points
    .venv/bin/python benchmarks/bench_projection.py --skip-laz # (a) only
    .venv/bin/python benchmarks/bench_projection.py --startup  # per-job start-up only

Timings are the best of ``--repeat`` runs; the machine is shared, expect noise.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

FACES = ("px", "py", "nx", "ny")
SIZE = 512


def make_scan(n_points: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A TLS-like scan in scan order: columns of azimuth, elevation -40..60 deg inside.

    Ground at 1.5 m below the scanner, stems as azimuth sectors at 2-60 m, a canopy above,
    5 % of the rays without return (dropped, as a TLS does).
    """
    rng = np.random.default_rng(seed)
    n_el = max(2, int(round(np.sqrt(n_points / 3.6 / 0.95))))
    n_az = max(2, int(np.ceil(n_points / 0.95 / n_el)))
    az = np.linspace(-np.pi, np.pi, n_az, endpoint=False, dtype=np.float64)
    el = np.radians(np.linspace(-40.0, 60.0, n_el, dtype=np.float64))
    # obstacles per azimuth column: a stem distance that persists over a few columns
    seg = rng.integers(3, 40, size=n_az // 3 + 2)
    stem_d = np.repeat(rng.uniform(2.0, 60.0, seg.size), seg)[:n_az]
    canopy = 8.0 + 6.0 * rng.random(n_az)
    A = np.repeat(az, n_el)
    E = np.tile(el, n_az)
    sin_e, cos_e = np.sin(E), np.cos(E)
    with np.errstate(divide="ignore"):
        ground = np.where(sin_e < -1e-3, 1.5 / -np.minimum(sin_e, -1e-3), np.inf)
    d = np.repeat(stem_d, n_el) / np.maximum(cos_e, 1e-3)
    top = np.where(sin_e > 1e-3, np.repeat(canopy, n_el) / np.maximum(sin_e, 1e-3), np.inf)
    r = np.minimum(np.minimum(ground, d), top)
    r = np.minimum(r, 60.0) + rng.normal(0.0, 0.005, r.size)
    keep = rng.random(r.size) > 0.05
    A, E, r, sin_e, cos_e = A[keep], E[keep], r[keep], sin_e[keep], cos_e[keep]
    A, E, r, sin_e, cos_e = (a[:n_points] for a in (A, E, r, sin_e, cos_e))
    x = r * cos_e * np.cos(A)
    y = r * cos_e * np.sin(A)
    z = r * sin_e
    shade = np.clip(255 * (1.0 - r / 70.0), 0, 255).astype(np.uint8)
    return {
        "x": x,
        "y": y,
        "z": z,
        "range": r.astype(np.float32),
        "valid": np.ones(r.size, dtype=bool),
        "red": shade,
        "green": (shade * 0.8 + 30).astype(np.uint8),
        "blue": rng.integers(0, 120, r.size, dtype=np.uint8),
        "gt_label": (np.abs(sin_e) < 0.3).astype(np.uint8) & (r < 30),
    }


def ours(scan: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    from cubeseg.projection.cubemap import project_to_faces, rasterize_nearest

    face, pixel = project_to_faces(
        scan["x"], scan["y"], scan["z"], scan["valid"], faces=FACES, face_size=SIZE
    )
    return rasterize_nearest(face, pixel, scan["range"], n_faces=len(FACES), face_size=SIZE)


def numpy_baseline(scan: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The usual range-image method: numpy face/pixel, sort far-to-near, last write wins."""
    x, y, z, valid, rng = scan["x"], scan["y"], scan["z"], scan["valid"], scan["range"]
    S, F = SIZE, len(FACES)
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    isx = (ax >= ay) & (ax >= az)
    isy = ~isx & (ay >= az)
    full = np.where(isx, (x <= 0).astype(np.int8), np.where(isy, 2 + (y <= 0), 4 + (z <= 0)))
    m = np.where(isx, ax, np.where(isy, ay, az))
    # right / up components per face: px(-y,z) nx(y,z) py(x,z) ny(-x,z) pz(y,x) nz(-y,x)
    sign_r = np.array([-1, 1, 1, -1, 1, -1], dtype=np.float64)[full]
    u = sign_r * np.where(full < 2, y, np.where(full < 4, x, y)) / m
    v = np.where(full < 4, z, x) / m
    col = np.clip(np.floor((u + 1) * 0.5 * S), 0, S - 1).astype(np.int64)
    row = np.clip(np.floor((1 - v) * 0.5 * S), 0, S - 1).astype(np.int64)
    fmap = np.full(6, -1, dtype=np.int64)
    for i, name in enumerate(FACES):
        fmap[("px", "nx", "py", "ny", "pz", "nz").index(name)] = i
    face = fmap[full]
    face[~valid] = -1
    sel = np.flatnonzero(face >= 0)
    pix = face[sel] * (S * S) + row[sel] * S + col[sel]
    order = np.argsort(-rng[sel], kind="stable")  # far first, nearest written last
    img = np.full(F * S * S, -1, dtype=np.int64)
    img[pix[order]] = sel[order]
    count = np.bincount(pix, minlength=F * S * S).astype(np.uint32)
    return img.reshape(F, S, S), count.reshape(F, S, S)


def best_of(fn, arg, repeat: int) -> tuple[float, float, object]:
    """Best wall time, best CPU time (all threads of this process) and the last result."""
    best, best_cpu, out = np.inf, np.inf, None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn(arg)
        best = min(best, time.perf_counter() - t)
        best_cpu = min(best_cpu, time.process_time() - c)
    return best, best_cpu, out


def write_laz(scan: dict[str, np.ndarray], path: Path) -> None:
    import laspy

    header = laspy.LasHeader(point_format=7, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.offsets = np.zeros(3)
    header.add_extra_dims(
        [
            laspy.ExtraBytesParams(name="gt_label", type=np.uint8),
            laspy.ExtraBytesParams(name="tree_id", type=np.int32),
        ]
    )
    n = scan["x"].size
    chunk = 2_000_000
    with laspy.open(path, mode="w", header=header) as writer:
        for a in range(0, n, chunk):
            b = min(a + chunk, n)
            rec = laspy.ScaleAwarePointRecord.zeros(b - a, header=header)
            rec.x, rec.y, rec.z = scan["x"][a:b], scan["y"][a:b], scan["z"][a:b]
            rec.red = scan["red"][a:b].astype(np.uint16) * 257
            rec.green = scan["green"][a:b].astype(np.uint16) * 257
            rec.blue = scan["blue"][a:b].astype(np.uint16) * 257
            rec.intensity = (scan["range"][a:b] * 1000).astype(np.uint16)
            rec.classification = np.where(scan["gt_label"][a:b] == 1, 5, 2).astype(np.uint8)
            rec.return_number = np.ones(b - a, dtype=np.uint8)
            rec.number_of_returns = np.ones(b - a, dtype=np.uint8)
            rec.gt_label = scan["gt_label"][a:b]
            rec.tree_id = scan["gt_label"][a:b].astype(np.int32)
            writer.write_points(rec)


_CHILD = r"""
import json, os, resource, sys, threading, time
mode, laz, work = sys.argv[1], sys.argv[2], sys.argv[3]
out = {}
peak_anon = [0]  # RssAnon (kB) sampled every 20 ms: RSS without file-backed (mmap) pages
stop = threading.Event()
def sample():
    while not stop.wait(0.02):
        try:
            with open("/proc/self/status") as fh:
                for line in fh:
                    if line.startswith("RssAnon:"):
                        peak_anon[0] = max(peak_anon[0], int(line.split()[1]))
        except OSError:
            return
threading.Thread(target=sample, daemon=True).start()
# imports before the clock, for both sides: the baseline's clock starts after `import laspy`
if mode == "laspy":
    import laspy
    t, c = time.perf_counter(), os.times()
    las = laspy.read(laz)
    out["n"] = len(las.points)
elif mode == "spherical":
    from cubeseg.memory import keep_freed_memory
    from cubeseg.projection.spherical import write_spherical
    keep_freed_memory()  # as workflow/scripts/spherical.py does
    t, c = time.perf_counter(), os.times()
    out["n"] = write_spherical(laz, work + "/s.parquet", scan_name="bench")["n_points"]
else:
    # exactly the imports of workflow/scripts/cubemap.py: what write_faces imports itself
    # (pyarrow.parquet, zarr, PIL) is inside the clock, as it is in the rule's job
    from cubeseg import kernels  # noqa: F401
    from cubeseg.memory import keep_freed_memory
    from cubeseg.projection.cubemap import write_faces
    keep_freed_memory()  # as workflow/scripts/cubemap.py does
    prev = sys.argv[4] if len(sys.argv) > 4 else work + "/prev"
    t, c = time.perf_counter(), os.times()
    out["n"] = write_faces(work + "/s.parquet", work + "/f.zarr", preview_dir=prev)["n_points"]
out["s"] = time.perf_counter() - t
c2 = os.times()
stop.set()
out["anon_gb"] = peak_anon[0] / 2**20
out["cpu_s"] = sum(c2[:4]) - sum(c[:4])  # this process and its finished children
out["maxrss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20
out["maxrss_children_gb"] = kids
with open("/proc/self/status") as fh:
    hwm = [line.split()[1] for line in fh if line.startswith("VmHWM:")]
out["vmhwm_gb"] = int(hwm[0]) / 2**20 if hwm else float("nan")
print("RESULT " + json.dumps(out))
"""

# Linux keeps ru_maxrss across fork + exec: a child started straight from this (large)
# process would report this process's peak. A small launcher process in between makes the
# measured child's ru_maxrss its own (the launcher's memory is small when it forks).
_LAUNCHER = r"""
import subprocess, sys
sys.exit(subprocess.run([sys.executable, "-c", *sys.argv[1:]]).returncode)
"""


def run_child(mode: str, laz: Path, work: Path, previews: str | None = None) -> dict:
    """Run one stage in a fresh process, as Snakemake runs each rule in a job of its own."""
    extra = [previews] if previews else []
    proc = subprocess.run(
        [sys.executable, "-c", _LAUNCHER, _CHILD, mode, str(laz), str(work), *extra],
        capture_output=True,
        text=True,
        check=False,
    )
    for line in proc.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"{mode} child failed:\n{proc.stdout}\n{proc.stderr}")


def write_probe(work: Path, nbytes: int) -> float:
    """Seconds to write (and sync) a new file of ``nbytes``: the machine's page-cache state.

    On this project's VM, writing a new file is sometimes 25x slower in the kernel than at
    other times (e.g. 9.9 s vs 0.36 s for 1.36 GB with dd, back to back), while anonymous
    memory is not affected. The spherical stage writes a file that size and laspy.read writes
    nothing, so the probe is printed beside (b).
    """
    path = work / "probe.bin"
    block = b"\0" * (4 << 20)
    t = time.perf_counter()
    with open(path, "wb") as fh:
        for _ in range(max(1, nbytes // len(block))):
            fh.write(block)
    os.sync()
    dt = time.perf_counter() - t
    path.unlink()
    return dt


def bench_laz(
    laz: Path, work: Path, repeat: int, previews: str | None, recycle: bool = False
) -> dict:
    """(b) and (c): best of ``repeat`` rounds, each round laspy.read, spherical, cubemap.

    A fresh process first runs both stages on a small LAZ (a warm-up: the interpreter's and
    the libraries' files are in the page cache, as for every job after a DAG's first).

    Before each stage its outputs of the previous round are deleted, as Snakemake deletes a
    job's existing outputs before it runs the job (``Job.prepare``).

    ``recycle``: before each measured process (the baseline's too), write and delete a file
    of the Parquet's size, so that the page cache the stage writes into is made of pages the
    kernel has just freed, not of fresh pages that this VM may have handed back to its host
    (see :func:`write_probe`). It isolates the cost of our code from that of the VM.
    """
    small = work / "small"
    small.mkdir(exist_ok=True)
    write_laz(make_scan(20_000), small / "scan.laz")
    for mode in ("spherical", "cubemap"):
        run_child(mode, small / "scan.laz", small)
    best: dict[str, dict] = {}
    rounds: dict[str, list[float]] = {}
    for _ in range(repeat):
        for mode in ("laspy", "spherical", "cubemap"):
            # flush dirty pages first: the write-back of an earlier round's 1.4 GB Parquet must
            # not fall into a later measurement (this disk is virtual and slow to write)
            t = time.perf_counter()
            os.sync()
            sync_s = time.perf_counter() - t
            if recycle:
                write_probe(work, int(1.4e9))
            if mode == "cubemap":  # the spherical output just written
                best.setdefault("sync_after_spherical_s", []).append(round(sync_s, 2))
            outputs = {"spherical": ["s.parquet"], "cubemap": ["f.zarr", "prev"]}.get(mode, [])
            if mode == "cubemap" and previews:
                outputs.append(previews)
            for name in outputs:  # Snakemake removes a job's old outputs before the job
                path = work / name
                if path.is_dir():
                    shutil.rmtree(path)
                else:
                    path.unlink(missing_ok=True)
            r = run_child(mode, laz, work, previews if mode == "cubemap" else None)
            rounds.setdefault(mode, []).append(r["s"])
            if mode not in best or r["s"] < best[mode]["s"]:
                best[mode] = r
            best.setdefault("peak", {})
            for k in ("maxrss_gb", "maxrss_children_gb", "anon_gb"):
                key = f"{mode}_{k}"
                best["peak"][key] = max(best["peak"].get(key, 0.0), r[k])
    # a round's three processes run within seconds of each other, under the same machine
    # state; the ratio per round is the paired comparison (this shared machine's speed
    # changes by up to 2x within minutes)
    parquet_bytes = (work / "s.parquet").stat().st_size
    best["probe_s"] = [write_probe(work, parquet_bytes) for _ in range(2)]
    best["parquet_gb"] = parquet_bytes / 1e9
    best["round_ratios"] = [
        (s + c) / b
        for b, s, c in zip(rounds["laspy"], rounds["spherical"], rounds["cubemap"], strict=True)
    ]
    best["rounds"] = rounds
    return best


def laz_rows(r: dict, repeat: int) -> tuple[list, list[str]]:
    """Table rows and notes of (b) and (c) from :func:`bench_laz`."""
    rows, extra = [], []
    base, sph, cub = r["laspy"], r["spherical"], r["cubemap"]
    t_b = sph["s"] + cub["s"]
    rows.append(("(b) LAZ -> Parquet -> Zarr", t_b, base["s"], t_b / base["s"],
                 "<= 1.5x laspy.read", t_b / base["s"] <= 1.5))  # fmt: skip
    extra.append(f"(b) spherical {sph['s']:.2f} s (CPU {sph['cpu_s']:.2f} s incl. "
                 f"its decompression worker) + cubemap {cub['s']:.2f} s (CPU "
                 f"{cub['cpu_s']:.2f} s); laspy.read {base['s']:.2f} s (CPU "
                 f"{base['cpu_s']:.2f} s); best of {repeat}, each stage in a "
                 "fresh process")  # fmt: skip
    extra.append(f"(b) machine state after the rounds: writing a new {r['parquet_gb']:.2f} GB file (the "
                 f"Parquet's size) and syncing took {r['probe_s'][0]:.2f} s, then {r['probe_s'][1]:.2f} s "
                 "(about 0.7 s per GB when this VM's page cache is fast; see write_probe)")  # fmt: skip
    rr = sorted(r["round_ratios"])
    extra.append(f"(b) ratio per round (paired, same moment): {', '.join(f'{x:.2f}' for x in r['round_ratios'])}; median {rr[len(rr) // 2]:.2f}")  # fmt: skip
    per_round = zip(
        r["rounds"]["laspy"], r["rounds"]["spherical"], r["rounds"]["cubemap"], strict=True
    )
    extra.append("(b) rounds, laspy.read / spherical + cubemap, s: " + "; ".join(f"{b:.2f} / {s:.2f} + {c:.2f}" for b, s, c in per_round))  # fmt: skip
    extra.append(f"(b) each stage starts after os.sync(); writing the spherical Parquet to disk "
                 f"took {r['sync_after_spherical_s']} s of sync after the spherical rounds (the "
                 "kernel does this in the background; not counted)")  # fmt: skip
    pk = r["peak"]
    # the spherical process and its worker run at once: count both (their shared buffer twice)
    peak = max(pk["spherical_maxrss_gb"] + pk["spherical_maxrss_children_gb"],
               pk["cubemap_maxrss_gb"])  # fmt: skip
    extra.append(f"(c) peak RSS (ru_maxrss): spherical {pk['spherical_maxrss_gb']:.2f}"
                 f" GB (its worker {pk['spherical_maxrss_children_gb']:.2f} GB), "
                 f"cubemap {pk['cubemap_maxrss_gb']:.2f} GB, laspy.read "
                 f"{pk['laspy_maxrss_gb']:.2f} GB; without file-backed pages (RssAnon "
                 f"sampled every 20 ms): spherical {pk['spherical_anon_gb']:.2f}, cubemap "
                 f"{pk['cubemap_anon_gb']:.2f} (it maps the Parquet), laspy.read "
                 f"{pk['laspy_anon_gb']:.2f} GB")  # fmt: skip
    rows.append(("(c) peak RSS of (b), GB", peak, pk["laspy_maxrss_gb"],
                 peak / pk["laspy_maxrss_gb"], "<= 3 GB", peak <= 3.0))  # fmt: skip

    return rows, extra


# a whole job process of each stage, interpreter start to exit, as the rule's script runs it
_JOBS = {
    "spherical": "from cubeseg.memory import keep_freed_memory\n"
    "from cubeseg.projection.spherical import write_spherical\n"
    "keep_freed_memory()\n"
    "write_spherical('scan.laz', 's.parquet', scan_name='s')\n",
    "cubemap": "from cubeseg import kernels\n"
    "from cubeseg.memory import keep_freed_memory\n"
    "from cubeseg.projection.cubemap import write_faces\n"
    "keep_freed_memory()\n"
    "kernels.set_num_threads(2)\n"
    "write_faces('s.parquet', 'f.zarr', preview_dir='prev')\n",
}


def bench_startup(work: Path, repeat: int) -> None:
    """Per-job start-up: each stage's whole job process on a 20 k-point LAZ.

    Wall and CPU time of the whole process (interpreter start to exit): on a machine loaded
    by other jobs the wall time grows with the load, the CPU time less.
    """
    write_laz(make_scan(20_000), work / "scan.laz")
    times: dict[str, list[tuple[float, float]]] = {}
    for _ in range(repeat):
        for stage, code in _JOBS.items():
            for name in ("f.zarr", "prev") + (("s.parquet",) if stage == "spherical" else ()):
                path = work / name
                if path.is_dir():
                    shutil.rmtree(path)
                else:
                    path.unlink(missing_ok=True)
            t, c = time.perf_counter(), os.times()
            subprocess.run([sys.executable, "-c", code], cwd=work, check=True)
            c2 = os.times()
            cpu = c2.children_user + c2.children_system - c.children_user - c.children_system
            times.setdefault(stage, []).append((time.perf_counter() - t, cpu))
    print(f"per-job start-up, 20 k points, {repeat} rounds: wall s / CPU s (the job and its "
          "children)")  # fmt: skip
    for key, ts in times.items():
        print(f"  {key:10s} {', '.join(f'{t:.2f} / {c:.2f}' for t, c in ts)}")


def print_rows(rows: list, extra: list[str]) -> None:
    print()
    print("ratio: (a) baseline / ours (speed-up); (b), (c) ours / baseline")
    print(f"{'measure':32s} {'ours':>9s} {'baseline':>9s} {'ratio':>8s}  {'goal':20s} ok")
    for name, a, b, ratio, goal, ok in rows:
        print(f"{name:32s} {a:9.3f} {b:9.3f} {ratio:8.2f}  {goal:20s} {'yes' if ok else 'NO'}")
    for line in extra:
        print(line)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--points", type=int, default=20_000_000)
    ap.add_argument("--quick", action="store_true", help="2 M points")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip-laz", action="store_true", help="only (a)")
    ap.add_argument("--previews", help="keep the PNG previews of (b) in this folder")
    ap.add_argument("--laz", type=Path, help="only (b)/(c), on this existing LAZ file")
    ap.add_argument(
        "--recycle-page-cache",
        action="store_true",
        help="(b): write and delete a 1.4 GB file before each measured process (see bench_laz)",
    )
    ap.add_argument(
        "--startup",
        action="store_true",
        help="only the per-job start-up of each stage",
    )
    args = ap.parse_args()
    if args.startup:
        with tempfile.TemporaryDirectory(prefix="bench_projection_") as tmp:
            bench_startup(Path(tmp), args.repeat)
        return
    if args.laz is not None:
        with tempfile.TemporaryDirectory(prefix="bench_projection_") as tmp:
            r = bench_laz(args.laz, Path(tmp), args.repeat, args.previews, args.recycle_page_cache)
        rows, extra = laz_rows(r, args.repeat)
        print_rows(rows, extra)
        return
    n = 2_000_000 if args.quick else args.points
    load = os.getloadavg()
    from cubeseg import kernels

    print(f"points {n:,}  faces {FACES} S={SIZE}  kernels: {kernels.get_num_threads()} "
          f"threads  cpus {os.cpu_count()}")  # fmt: skip
    t = time.perf_counter()
    scan = make_scan(n)
    print(f"scan built in {time.perf_counter() - t:.1f} s; ranges "
          f"{scan['range'].min():.1f}-{scan['range'].max():.1f} m")  # fmt: skip
    ours({k: v[:1000] for k, v in scan.items()})  # warm-up: first touch of the kernels' pages
    rows = []
    t_ours, c_ours, (idx, cnt) = best_of(ours, scan, args.repeat)
    t_np, c_np, (idx_np, cnt_np) = best_of(numpy_baseline, scan, max(1, args.repeat - 1))
    same_count = bool(np.array_equal(cnt, cnt_np))
    agree = float(np.mean(idx == idx_np))
    d_ours = np.where(idx >= 0, scan["range"][np.maximum(idx, 0)], np.nan)
    d_np = np.where(idx_np >= 0, scan["range"][np.maximum(idx_np, 0)], np.nan)
    same_depth = bool(np.array_equal(d_ours, d_np, equal_nan=True))
    rows.append(("(a) project + raster, wall s", t_ours, t_np, t_np / t_ours, ">= 10x faster",
                 t_np / t_ours >= 10))  # fmt: skip
    rows.append(("(a) same, CPU s (all threads)", c_ours, c_np, c_np / c_ours, "(for reference)",
                 c_np / c_ours >= 10))  # fmt: skip
    print(f"(a) counts identical: {same_count}; winners' depth identical: {same_depth}; "
          f"same winner index: {agree:.4%} (numpy ties go to the last index)")  # fmt: skip

    extra = []
    if not args.skip_laz:
        if importlib.util.find_spec("cubeseg.projection.spherical") is None:
            print("(b)/(c) skipped: cubeseg.projection.spherical is not available yet")
        else:
            with tempfile.TemporaryDirectory(prefix="bench_projection_") as tmp:
                work = Path(tmp)
                laz = work / "scan.laz"
                t = time.perf_counter()
                write_laz(scan, laz)
                del scan, idx, cnt, idx_np, cnt_np, d_ours, d_np
                print(f"LAZ written in {time.perf_counter() - t:.1f} s "
                      f"({laz.stat().st_size / 2**20:.0f} MiB)")  # fmt: skip
                r = bench_laz(laz, work, args.repeat, args.previews, args.recycle_page_cache)
                rows_b, extra_b = laz_rows(r, args.repeat)
                rows += rows_b
                extra += extra_b

    print(f"load average before the run: {load[0]:.2f} (1 min) on {os.cpu_count()} cpus")
    print_rows(rows, extra)


if __name__ == "__main__":
    main()
