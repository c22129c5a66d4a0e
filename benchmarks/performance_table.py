"""Per-rule wall time and peak memory of finished workflow runs, as Markdown tables.

Reads every Snakemake ``benchmark:`` file under ``RUN/results/benchmarks/`` (one run
directory per configuration, each made by ``snakemake -d RUN ...``) and the number of points
of each scan (the row count of ``RUN/results/spherical/{scan}.parquet``), and prints:

1. per run, one row per job: rule, job, points, wall seconds, CPU seconds, peak RSS
   (``max_rss``) and seconds per million points for the per-scan rules;
2. across runs, one row per per-scan rule: seconds per million points and the largest peak
   RSS at each run's scan size, so that anyone sees whether the cost grows linearly.

Usage::

    .venv/bin/python benchmarks/performance_table.py RUN [RUN ...] \\
        [--markdown docs/performance.md --section NAME]

``--markdown`` replaces the section between ``<!-- performance:NAME -->`` and
``<!-- /performance:NAME -->`` of that file with the tables (and appends the section when
the file has none). Snakemake measures ``max_rss`` of the job's process tree in MB every
few seconds (psutil), so a job shorter than that may show no figure (``-``).
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

import pyarrow.parquet as pq


def scan_points(run: Path) -> dict[str, int]:
    """Points of every scan of a run: the spherical Parquet's rows."""
    return {
        p.stem: int(pq.ParquetFile(p).metadata.num_rows)
        for p in sorted((run / "results" / "spherical").glob("*.parquet"))
    }


def _number(value: str) -> float:
    try:
        return float(value)
    except ValueError:  # Snakemake writes "NA" when it sampled nothing
        return math.nan


def read_jobs(run: Path) -> list[dict]:
    """One dict per benchmark file: rule, job, scan (or None), seconds, cpu_s, rss_mb."""
    root = run / "results" / "benchmarks"
    points = scan_points(run)
    jobs = []
    for path in sorted(root.rglob("*.tsv")):
        rel = path.relative_to(root).with_suffix("")
        rule = rel.parts[0] if len(rel.parts) > 1 else rel.name
        job = "/".join(rel.parts[1:])
        with path.open() as f:
            rows = list(csv.DictReader(f, delimiter="\t"))
        if not rows:
            continue
        last = rows[-1]
        scan = rel.parts[-1] if len(rel.parts) > 1 and rel.parts[-1] in points else None
        jobs.append(
            {
                "rule": rule,
                "job": job,
                "scan": scan,
                "points": points.get(scan) if scan else None,
                "seconds": _number(last.get("s", "")),
                "cpu_s": _number(last.get("cpu_time", "")),
                "rss_mb": _number(last.get("max_rss", "")),
            }
        )
    return jobs


def _fmt(x: float | None, spec: str) -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, spec)


def job_table(run: Path, jobs: list[dict]) -> str:
    lines = [
        f"Run `{run}`: {len(jobs)} jobs, wall time summed over jobs "
        f"{sum(j['seconds'] for j in jobs if math.isfinite(j['seconds'])) / 60:.1f} min.",
        "",
        "| rule | job | points (M) | wall s | CPU s | peak RSS (GB) | s per M points |",
        "|---|---|---|---|---|---|---|",
    ]
    for j in jobs:
        m = j["points"] / 1e6 if j["points"] else None
        lines.append(
            f"| {j['rule']} | {j['job'] or '-'} | {_fmt(m, '.1f')} | {_fmt(j['seconds'], '.1f')} "
            f"| {_fmt(j['cpu_s'], '.1f')} | {_fmt(j['rss_mb'] / 1e3, '.2f')} "
            f"| {_fmt(j['seconds'] / m if m else None, '.2f')} |"
        )
    return "\n".join(lines)


def scaling_table(runs: list[tuple[Path, list[dict]]]) -> str:
    """Per per-scan rule and run: median s per M points over its jobs and the largest RSS."""
    rules = sorted({j["rule"] for _, jobs in runs for j in jobs if j["points"]})
    sizes = []
    for _, jobs in runs:
        pts = [j["points"] for j in jobs if j["points"]]
        sizes.append(f"{sum(pts) / len(pts) / 1e6:.1f} M" if pts else "-")
    head = "| rule | " + " | ".join(f"s per M points at {s}" for s in sizes)
    head += " | " + " | ".join(f"peak RSS (GB) at {s}" for s in sizes) + " |"
    lines = [head, "|---" * (1 + 2 * len(runs)) + "|"]
    for rule in rules:
        per_m, rss = [], []
        for _, jobs in runs:
            js = [j for j in jobs if j["rule"] == rule and j["points"]]
            r = sorted(j["seconds"] / (j["points"] / 1e6) for j in js)
            per_m.append(_fmt(r[len(r) // 2] if r else None, ".2f"))
            mb = [j["rss_mb"] for j in js if math.isfinite(j["rss_mb"])]
            rss.append(_fmt(max(mb) / 1e3 if mb else None, ".2f"))
        lines.append(f"| {rule} | " + " | ".join(per_m) + " | " + " | ".join(rss) + " |")
    return "\n".join(lines)


def update_section(path: Path, name: str, text: str) -> None:
    """Replace (or append) the ``<!-- performance:name -->`` section of a Markdown file."""
    start, end = f"<!-- performance:{name} -->", f"<!-- /performance:{name} -->"
    body = path.read_text() if path.exists() else ""
    block = f"{start}\n{text.rstrip()}\n{end}"
    if start in body and end in body:
        head, rest = body.split(start, 1)
        body = head + block + rest.split(end, 1)[1]
    else:
        body = body.rstrip() + ("\n\n" if body else "") + block + "\n"
    path.write_text(body)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", type=Path, nargs="+", help="run directories (each holds results/)")
    ap.add_argument("--markdown", type=Path, help="write the tables into this Markdown file")
    ap.add_argument("--section", default="runs", help="section name in --markdown")
    args = ap.parse_args()
    runs = [(run, read_jobs(run)) for run in args.runs]
    parts = [job_table(run, jobs) for run, jobs in runs]
    parts.append(
        "Per-scan rules across runs (median over a rule's jobs):\n\n" + scaling_table(runs)
    )
    text = "\n\n".join(parts)
    print(text)
    if args.markdown:
        update_section(args.markdown, args.section, text)


if __name__ == "__main__":
    main()
