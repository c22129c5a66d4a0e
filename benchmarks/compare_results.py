"""Compare two runs' ``results/`` folders file by file (the identity check of a refactor).

Usage::

    python benchmarks/compare_results.py RUN_A/results RUN_B/results

Every file under both folders is hashed (SHA-256), except the ones that hold times or
paths by nature: Snakemake's benchmark files, logs, the HTML report and the runtime
table; a training log (``models/*.log.csv``) is compared without its ``seconds`` column. Prints one line per file that differs or exists on one side only, then a summary;
exits 1 when anything differs, 0 when every compared file is byte-identical.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

#: Parts of a relative path that mark files which hold wall times, logs or machine paths.
SKIPPED_PARTS = ("benchmarks", "logs", "log")
SKIPPED_NAMES = ("report.html", "runtimes.csv")


def _skipped(rel: Path) -> bool:
    return any(p in SKIPPED_PARTS for p in rel.parts) or rel.name in SKIPPED_NAMES


def _without_seconds(path: Path) -> bytes:
    """A training log's bytes without its wall-time column ``seconds``."""
    lines = path.read_text().splitlines()
    if not lines:
        return b""
    header = lines[0].split(",")
    if "seconds" not in header:
        return path.read_bytes()
    j = header.index("seconds")
    rows = [",".join(c for i, c in enumerate(line.split(",")) if i != j) for line in lines]
    return "\n".join(rows).encode()


def digest_tree(root: Path) -> dict[str, str]:
    """SHA-256 of every compared file under ``root``, keyed by its relative path."""
    out: dict[str, str] = {}
    for path in sorted(root.rglob("*")):
        rel = path.relative_to(root)
        if path.is_file() and not _skipped(rel):
            h = hashlib.sha256()
            if path.name.endswith(".log.csv"):
                h.update(_without_seconds(path))
            else:
                with path.open("rb") as f:
                    for block in iter(lambda: f.read(1 << 20), b""):
                        h.update(block)
            out[rel.as_posix()] = h.hexdigest()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("a", type=Path, help="first results folder")
    parser.add_argument("b", type=Path, help="second results folder")
    args = parser.parse_args(argv)
    for d in (args.a, args.b):
        if not d.is_dir():
            parser.error(f"{d}: not a folder")
    da, db = digest_tree(args.a), digest_tree(args.b)
    differ = 0
    for rel in sorted(set(da) | set(db)):
        if rel not in db:
            print(f"only in {args.a}: {rel}")
        elif rel not in da:
            print(f"only in {args.b}: {rel}")
        elif da[rel] != db[rel]:
            print(f"differs: {rel}")
        else:
            continue
        differ += 1
    same = len(set(da) & set(db)) - sum(1 for r in set(da) & set(db) if da[r] != db[r])
    print(f"{same} files byte-identical, {differ} differ or exist on one side only")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
