"""Peak memory and time of the plot rules at tens of millions of points (docs/plots.md).

A plot of ``--sizes`` million points is built from a finished multi-station run: every point
of each of the plot's station LAZ (``results/labeled/{model}/{station}.laz``) is written
``k`` or ``k + 1`` times (``k`` chosen so that the stations keep their shares of the
plot; seeded), each copy but the first moved by a seeded Gaussian jitter of ``--jitter-m``
(1 cm root mean square in 3D) on the LAS integer grid, into station LAZ of the same point
format and extra dimensions; beside each one the station's spherical Parquet (its
``valid`` column, copied, and its metadata, the scanner's position) and its ground Parquet
(flags copied, heights moved with the points' z). Copies follow their original, so each
station's points stay in scan order.

Each rule's library call then runs in a fresh process, in the environment the workflow
gives its jobs (:data:`cubeseg.memory.JOB_ENVIRONMENT`), with the arguments the rule gives
it (the run's config, validated with the schema's defaults): ``fuse``
(:func:`cubeseg.projection.fuse.label_plot`), with ``--inventory`` ``inventory_plot``
(:func:`cubeseg.inventory.inventory.write_plot_inventory` on the fused LAZ), with
``--merged`` ``fuse_merged`` (:func:`cubeseg.projection.merged.label_merged`) on the
stations' raw scans (``results/scans/{station}.laz``) replicated the same way into one
merged cloud, with one virtual station per station (at its scanner): viewpoint ``v``'s
labelled LAZ holds every merged point with its station's ``stem_prob``, ``n_views`` 1 and
``n_direct`` 1 on station ``v``'s points, 0 elsewhere (point format 6 with those three
dimensions only: the fusion reads no other field of a viewpoint), its spherical Parquet
``valid`` and ``range``. Printed: one row per (rule, size) with the wall time, the CPU
time (user and system), the machine's load average (1 minute) when the process started
(other work slows the wall time), the peak resident memory of the process
(``ru_maxrss`` of that child, from ``os.wait4``) and that over the plot's points, then, per
rule, the growth from the smallest size to the largest (the ratio of the peaks against
that of the points, and the extra bytes per extra point).

Size 0 runs the rules on the run's own stations as they are (no copies), which checks
outputs across code changes: the fused LAZ is kept as ``DATA/0M/{plot}.laz``. With
``--phases`` each process also prints the peak memory and the seconds of each of its main
steps (:data:`PHASES`; memory sampled every 20 ms, so a shorter peak may be missed).

Usage::

    .venv/bin/python benchmarks/bench_fuse_memory.py /tmp/msrun --sizes 20 100
    .venv/bin/python benchmarks/bench_fuse_memory.py /tmp/msrun --sizes 0 --phases
    .venv/bin/python benchmarks/bench_fuse_memory.py /tmp/msrun --sizes 20 50 \\
        --merged --inventory --data /tmp/fuse_data   # kept there and reused by later runs

Without ``--data`` the plots are built in a temporary directory, deleted at the end. A plot
of 100 M points takes about 1.4 GB of LAZ for its stations, as much for the merged cloud
and 0.6 GB per viewpoint.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import laspy
import numpy as np
import yaml

from cubeseg.io.lasout import _las_writer
from cubeseg.io.spherical_store import SphericalWriter, open_spherical, to_arrow
from cubeseg.io.stores import read_ground, write_ground_file
from cubeseg.memory import JOB_ENVIRONMENT

ROOT = Path(__file__).resolve().parents[1]
_CHUNK = 500_000  # source points per chunk of the copying

_FUSE = """
import json, sys
from cubeseg.projection.fuse import PlotSettings, label_plot
a = json.loads(sys.argv[1])
label_plot(a["stations"], a["labeled"], a["spherical"], a["out"],
           PlotSettings(**a["settings"]), grounds=a["ground"])
"""

_INVENTORY = """
import json, sys
from cubeseg.inventory.inventory import write_plot_inventory
a = json.loads(sys.argv[1])
write_plot_inventory(a["out"], a["ground"], a["spherical"], a["csv"], a["gpkg"],
                     **a["inventory"])
"""

_MERGED = """
import json, sys
from cubeseg.projection.fuse import PlotSettings
from cubeseg.projection.merged import label_merged
a = json.loads(sys.argv[1])
label_merged(a["stations"], a["vp_labeled"], a["vp_spherical"], a["cloud"], a["merged_out"],
             PlotSettings(**a["settings"]), ground=a["merged_ground"])
"""


#: With ``--phases``: the library functions each rule's process is timed through (module,
#: name), in the order they run.
PHASES = {
    "fuse": [("cubeseg.projection.fuse", n) for n in
             ("_read_stations", "fuse_probabilities", "refine_labels", "write_plot_las")],
    "inventory_plot": [("cubeseg.inventory.inventory", n) for n in
                       ("_read_plot_ground", "_read_stem_points", "tree_inventory",
                        "_write_tables")],
    "fuse_merged": [("cubeseg.projection.merged", n) for n in
                    ("_sum_viewpoints", "read_station_columns", "fuse_probabilities",
                     "refine_labels")] + [("cubeseg.io.lasout", "write_labeled_las")],
}  # fmt: skip

# Prefixed to a rule's code with --phases: a thread samples the process's resident memory
# every 20 ms; each function of PHASES records the peak while it ran and its seconds, printed
# at the exit (the peak between two functions is printed as "between").
_PHASE_PROBE = """
import atexit, functools, importlib, threading, time
_peak, _marks, _t0, _lock = [0], [], [time.perf_counter()], threading.Lock()
def _rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096
def _sample():
    while True:
        with _lock:
            _peak[0] = max(_peak[0], _rss())
        time.sleep(0.02)
threading.Thread(target=_sample, daemon=True).start()
def _mark(what):
    with _lock:
        now = time.perf_counter()
        _marks.append((what, max(_peak[0], _rss()), now - _t0[0]))
        _peak[0], _t0[0] = 0, now
def _wrap(module, name):
    m = importlib.import_module(module)
    f = getattr(m, name)
    @functools.wraps(f)
    def g(*a, **k):
        _mark("between")
        try:
            return f(*a, **k)
        finally:
            _mark(name)
    setattr(m, name, g)
for _m, _n in PHASES:
    _wrap(_m, _n)
atexit.register(lambda: print("\\n".join(f"    {w}: {p / 2**30:.2f} GB, {t:.1f} s"
                                         for w, p, t in _marks), flush=True))
"""


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def rule_settings(configfiles: list[Path]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The settings the rules ``fuse`` and ``inventory_plot`` give the library for a model
    that is not the colour baseline (workflow/rules/common.smk): PlotSettings' fields and
    the inventory's."""
    from snakemake.utils import validate

    config: dict = {}
    for f in configfiles:
        config = _merge(config, yaml.safe_load(f.read_text()))
    validate(config, str(ROOT / "workflow/schemas/config.schema.yaml"))
    r = config["refinement"]
    plot = {
        "voxel_m": config["fusion"]["voxel_m"],
        "threshold": config["reprojection"]["threshold"],
        "forbid_ground": bool(config["ground"]["forbid_stem"]),
        "refinement": {k: v for k, v in r.items() if k != "enabled"} if r["enabled"] else None,
        "las_classes": config["reprojection"]["las_classes"],
    }
    inventory = {k: v for k, v in config["inventory"].items() if k != "match_distance_m"}
    return plot, inventory


def _copies(counts: list[int], n_points: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Per station: how many times each of its points is written (``k`` or ``k + 1``), so
    that the stations keep their shares of a plot of ``n_points``."""
    total = sum(counts)
    out = []
    for n in counts:
        m = round(n_points * n / total)
        k = np.full(n, m // n, dtype=np.int64)
        k[rng.choice(n, m % n, replace=False)] += 1
        out.append(k)
    return out


def _jitter(k: np.ndarray, sigma: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``(sum(k), 3)`` int32 offsets on the LAS grid (``sigma`` per axis in its units): 0
    for the first copy of each point."""
    m = int(k.sum())
    d = np.rint(rng.standard_normal((m, 3)) * sigma).astype(np.int32)
    d[np.cumsum(k) - k] = 0
    return d


class _Writers:
    """The files of one built plot, written station by station, chunk by chunk."""

    def __init__(self, out: Path, plot: str, stations: list[str], merged: bool) -> None:
        self.out, self.plot, self.stations, self.merged = out, plot, stations, merged
        self.files: list[Any] = []
        self.vp: list[Any] = []
        self.vp_sph: list[SphericalWriter] = []
        self.cloud: Any = None
        self.cloud_ground: list[tuple[np.ndarray, np.ndarray]] = []

    def _open(self, path: Path, header: laspy.LasHeader) -> Any:
        fh = open(path, "wb")  # noqa: SIM115 - closed in close()
        self.files.append(fh)
        return _las_writer(fh, header, True)

    def open_merged(self, raw_header: laspy.LasHeader, origins: np.ndarray) -> None:
        """The merged cloud's writer, and each viewpoint's labelled LAZ and spherical."""
        self.cloud = self._open(self.out / f"{self.plot}.merged.laz", raw_header)
        self.origins = origins
        for v in range(len(self.stations)):
            h = laspy.LasHeader(point_format=6, version="1.4")
            h.scales, h.offsets = raw_header.scales, raw_header.offsets
            h.add_extra_dims([laspy.ExtraBytesParams("stem_prob", np.float32),
                              laspy.ExtraBytesParams("n_views", np.uint8),
                              laspy.ExtraBytesParams("n_direct", np.uint8)])  # fmt: skip
            self.vp.append(self._open(self.out / f"vp{v}.laz", h))
            self.vp_sph.append(_spherical_writer(self.out / f"vp{v}.parquet", ("valid", "range")))

    def add_merged(
        self, raw: np.ndarray, station: int, prob: np.ndarray, valid: np.ndarray
    ) -> None:
        """Append a chunk of station ``station``'s replicated raw records to the merged
        cloud, and the same points to every viewpoint."""
        rec = laspy.PackedPointRecord(raw, self.cloud.header.point_format)
        self.cloud.write_points(rec)
        h = self.cloud.header
        xyz = np.column_stack([raw[c] * s + o for c, s, o in
                               zip("XYZ", h.scales, h.offsets, strict=True)])  # fmt: skip
        for v, w in enumerate(self.vp):
            r = laspy.ScaleAwarePointRecord.zeros(len(raw), header=w.header)
            r.array["X"], r.array["Y"], r.array["Z"] = raw["X"], raw["Y"], raw["Z"]
            r["stem_prob"], r["n_views"] = prob, np.ones(len(raw), np.uint8)
            r["n_direct"] = np.full(len(raw), int(v == station), np.uint8)
            w.write_points(r)
            rng = np.linalg.norm(xyz - self.origins[v], axis=1).astype(np.float32)
            self.vp_sph[v].add({"valid": valid, "range": rng})

    def close(self, sph_meta: list[dict[str, str]], n: int) -> None:
        if self.merged:
            self.cloud.close()
            for v, w in enumerate(self.vp):
                w.close()
                self.vp_sph[v].close({**sph_meta[v], "cubeseg.n_points": str(n),
                                      "cubeseg.scan": f"vp{v}"})  # fmt: skip
            g, h = (np.concatenate(a) for a in zip(*self.cloud_ground, strict=True))
            write_ground_file(self.out / f"{self.plot}.merged.ground.parquet", g, h,
                              method="copied", params={})  # fmt: skip
        for fh in self.files:
            fh.close()


def _spherical_writer(path: Path, columns: tuple[str, ...]) -> SphericalWriter:
    import pyarrow as pa

    types = {"valid": pa.bool_(), "range": pa.float32()}
    schema = pa.schema([pa.field(c, types[c], nullable=False) for c in columns])

    def to_batch(item: dict[str, np.ndarray]) -> pa.RecordBatch:
        return pa.RecordBatch.from_arrays([to_arrow(item[c], types[c]) for c in columns],
                                          schema=schema)  # fmt: skip

    return SphericalWriter(path, schema, "none", to_batch)


def _chunks(path: Path) -> Iterator[laspy.ScaleAwarePointRecord]:
    with laspy.open(str(path)) as reader:
        yield from reader.chunk_iterator(_CHUNK)


def _build_station(run: Path, model: str, station: str, i: int, k: np.ndarray,
                   sink: _Writers, rng: np.random.Generator,
                   jitter_m: float) -> tuple[dict[str, str], int]:  # fmt: skip
    """Write station ``i``'s replicated LAZ, spherical and ground (and its share of the
    merged files); returns its spherical metadata and its number of points."""
    res = run / "results"
    src = res / "labeled" / model / f"{station}.laz"
    sph = open_spherical(res / "spherical" / f"{station}.parquet", columns=("valid",))
    valid = np.asarray(sph.read(["valid"])["valid"], dtype=bool)
    ground, height = read_ground(res / "ground" / f"{station}.parquet", sph.n_points)
    with laspy.open(str(src)) as reader:
        header = copy.deepcopy(reader.header)
    sigma = jitter_m / np.sqrt(3) / np.asarray(header.scales)
    out = sink.out / f"{station}.laz"
    writer = sink._open(out, header)
    sph_out = _spherical_writer(sink.out / f"{station}.parquet", ("valid",))
    raw = _chunks(res / "scans" / f"{station}.laz") if sink.merged else None
    g_parts, h_parts = [], []
    done = 0
    for chunk in _chunks(src):
        m = len(chunk)
        kk = k[done : done + m]
        d = _jitter(kk, sigma, rng)
        rec = np.repeat(chunk.array, kk)
        for j, c in enumerate("XYZ"):
            rec[c] += d[:, j]
        writer.write_points(laspy.PackedPointRecord(rec, header.point_format))
        v = np.repeat(valid[done : done + m], kk)
        sph_out.add({"valid": v})
        g_parts.append(np.repeat(ground[done : done + m], kk))
        dz = (d[:, 2] * header.scales[2]).astype(np.float32)
        h_parts.append(np.repeat(height[done : done + m], kk) + dz)
        if raw is not None:
            r = np.repeat(next(raw).array, kk)
            for j, c in enumerate("XYZ"):
                r[c] += d[:, j]
            prob = np.repeat(np.asarray(chunk["stem_prob"]), kk)
            sink.add_merged(r, i, prob, v)
        done += m
    writer.close()
    n = int(k.sum())
    meta = {**sph.metadata, "cubeseg.n_points": str(n), "cubeseg.scan": station}
    meta["cubeseg.n_valid"] = str(int(k[valid].sum()))
    sph_out.close(meta)
    g, h = np.concatenate(g_parts), np.concatenate(h_parts)
    write_ground_file(sink.out / f"{station}.ground.parquet", g, h, method="copied", params={})
    if sink.merged:
        sink.cloud_ground.append((g, h))
    return meta, n


def build_plot(run: Path, plot: str, model: str, millions: float, out: Path, *,
               seed: int, jitter_m: float, merged: bool) -> None:  # fmt: skip
    """Write a plot of ``millions`` M points from the run's stations of ``plot`` into
    ``out`` (see the module docstring); ``out/done`` marks a finished one."""
    res = run / "results"
    stations = _stations(run, plot)
    counts = [laspy.open(str(res / "labeled" / model / f"{s}.laz")).header.point_count
              for s in stations]  # fmt: skip
    rng = np.random.default_rng(seed)
    ks = _copies(counts, int(millions * 1e6), rng)
    out.mkdir(parents=True, exist_ok=True)
    sink = _Writers(out, plot, stations, merged)
    if merged:
        from cubeseg.inventory.inventory import scanner_position

        raw_header = _raw_header(res, stations, counts)
        origins = np.array([scanner_position(res / "spherical" / f"{s}.parquet")
                            for s in stations])  # fmt: skip
        sink.open_merged(raw_header, origins)
    metas, n = [], 0
    for i, s in enumerate(stations):
        meta, m = _build_station(run, model, s, i, ks[i], sink, rng, jitter_m)
        metas.append(meta)
        n += m
        print(f"  built {s}: {m:,} points", flush=True)
    sink.close(metas, n)
    (out / "done").write_text(json.dumps({"points": n, "stations": stations, "merged": merged}))


def _raw_header(res: Path, stations: list[str], counts: list[int]) -> laspy.LasHeader:
    """Station 0's raw scan header, checked: every raw scan holds its labelled LAZ's
    points (in one point format and coordinate grid)."""
    headers = []
    for s, n in zip(stations, counts, strict=True):
        with laspy.open(str(res / "scans" / f"{s}.laz")) as r:
            headers.append(copy.deepcopy(r.header))
        h = headers[-1]
        if (
            h.point_count != n
            or h.point_format != headers[0].point_format
            or np.any(h.scales != headers[0].scales)
            or np.any(h.offsets != headers[0].offsets)
        ):
            raise SystemExit(f"{s}: its raw scan is not its labelled LAZ's points on one grid")
    return headers[0]


def _stations(run: Path, plot: str) -> list[str]:
    return sorted(p.name[: -len(".pose.json")]
                  for p in (run / "results" / "scans").glob(f"{plot}_*.pose.json"))  # fmt: skip


def _arguments(run: Path, plot: str, model: str, data: Path | None, stations: list[str],
               settings: tuple[dict, dict]) -> dict[str, Any]:  # fmt: skip
    """The rules' arguments on a built plot in ``data`` (None: the run's own files)."""
    res = run / "results"

    def path(kind: str, s: str) -> str:
        if data is None:
            own = {"laz": res / "labeled" / model / f"{s}.laz",
                   "sph": res / "spherical" / f"{s}.parquet",
                   "ground": res / "ground" / f"{s}.parquet"}  # fmt: skip
            return str(own[kind])
        return str(data / {"laz": f"{s}.laz", "sph": f"{s}.parquet",
                           "ground": f"{s}.ground.parquet"}[kind])  # fmt: skip

    work = data if data is not None else None
    return {
        "stations": stations,
        "labeled": [path("laz", s) for s in stations],
        "spherical": [path("sph", s) for s in stations],
        "ground": [path("ground", s) for s in stations],
        "settings": settings[0],
        "inventory": settings[1],
        "vp_labeled": [str(work / f"vp{v}.laz") for v in range(len(stations))] if work else [],
        "vp_spherical": [str(work / f"vp{v}.parquet") for v in range(len(stations))]
        if work
        else [],
        "cloud": str(work / f"{plot}.merged.laz") if work else "",
        "merged_ground": str(work / f"{plot}.merged.ground.parquet") if work else "",
    }


def _probed(rule: str, code: str) -> str:
    """``code`` with the phase probe of ``rule``'s functions before it."""
    return f"PHASES = {PHASES[rule]!r}\n" + _PHASE_PROBE + code


def _measure(code: str, args: dict[str, Any]) -> tuple[float, float, float]:
    """Wall seconds, CPU seconds (user and system) and peak RSS (bytes) of ``code`` in a
    fresh process."""
    env = {**os.environ, **JOB_ENVIRONMENT}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    t = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-c", code, json.dumps(args)], env=env)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"the benchmark process failed (exit status {proc.returncode})")
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss * 1024.0


def _row(rule: str, n: int, wall: float, cpu: float, rss: float, load: float) -> str:
    return (f"| {rule} | {n / 1e6:.1f} M | {wall:.1f} s | {cpu:.1f} s | {load:.1f} | "
            f"{rss / 2**30:.2f} GB | {rss / n:.1f} |")  # fmt: skip


def _growth(rows: list[tuple[str, float, int, float, float, float, float]]) -> None:
    for rule in dict.fromkeys(r[0] for r in rows):
        mine = sorted((r for r in rows if r[0] == rule and r[1] > 0), key=lambda r: r[2])
        if len(mine) < 2:
            continue
        a, b = mine[0], mine[-1]
        print(f"{rule}: {b[2] / a[2]:.2f}x the points, {b[4] / a[4]:.2f}x the peak; "
              f"{(b[4] - a[4]) / (b[2] - a[2]):.1f} bytes per extra point")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path, help="a finished multi-station run's working directory")
    ap.add_argument("--plot", default="mplot1")
    ap.add_argument("--model", default="dataset2")
    ap.add_argument(
        "--configfile",
        type=Path,
        nargs="+",
        default=None,
        help="the run's config (default: RUN/config/multistation.yaml)",
    )
    ap.add_argument(
        "--sizes",
        type=float,
        nargs="+",
        default=[20, 100],
        help="million points of each plot built (0: the run's own stations)",
    )
    ap.add_argument(
        "--data",
        type=Path,
        default=None,
        help="where the plots are built and kept (default: a temporary directory)",
    )
    ap.add_argument("--merged", action="store_true", help="also fuse_merged")
    ap.add_argument("--inventory", action="store_true", help="also inventory_plot")
    ap.add_argument(
        "--phases",
        action="store_true",
        help="print each step's peak memory and seconds (sampled every 20 ms)",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jitter-m", type=float, default=0.01)  # fmt: skip
    a = ap.parse_args()
    run = a.run.resolve()
    settings = rule_settings(a.configfile or [run / "config/multistation.yaml"])
    stations = _stations(run, a.plot)
    tmp = None if a.data else tempfile.mkdtemp(prefix="bench_fuse_memory_")
    base = a.data or Path(tmp)  # type: ignore[arg-type]
    rows = []
    try:
        for size in a.sizes:
            where = base / f"{size:g}M"
            if size > 0 and not (where / "done").exists():
                print(f"building a plot of {size:g} M points in {where}", flush=True)
                build_plot(run, a.plot, a.model, size, where, seed=a.seed,
                           jitter_m=a.jitter_m, merged=a.merged)  # fmt: skip
            if size > 0 and a.merged and not json.loads((where / "done").read_text())["merged"]:
                raise SystemExit(f"{where} was built without --merged: delete it first")
            where.mkdir(parents=True, exist_ok=True)
            args = _arguments(run, a.plot, a.model, where if size > 0 else None, stations,
                              settings)  # fmt: skip
            args.update(out=str(where / f"{a.plot}.laz"), csv=str(where / f"{a.plot}.csv"),
                        gpkg=str(where / f"{a.plot}.gpkg"),
                        merged_out=str(where / f"{a.plot}m.laz"))  # fmt: skip
            n = sum(laspy.open(p).header.point_count for p in args["labeled"])
            runs = [("fuse", _FUSE)] + [("inventory_plot", _INVENTORY)] * a.inventory
            runs += [("fuse_merged", _MERGED)] * (a.merged and size > 0)
            for rule, code in runs:
                load = os.getloadavg()[0]
                wall, cpu, rss = _measure(_probed(rule, code) if a.phases else code, args)
                rows.append((rule, size, n, wall, rss, cpu, load))
                print(_row(rule, n, wall, cpu, rss, load), flush=True)
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    print("| rule | points | wall | CPU | load | peak RSS | bytes per point |")
    print("|---|---|---|---|---|---|---|")
    for rule, _, n, wall, rss, cpu, load in rows:
        print(_row(rule, n, wall, cpu, rss, load))
    _growth(rows)


if __name__ == "__main__":
    main()
