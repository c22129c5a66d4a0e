"""Rule runtimes: the benchmark: files of every rule gathered into one table and chart."""

import logging
import sys
from pathlib import Path

from cubeseg.report import collect_runtimes

log = open(snakemake.log[0], "w")
sys.stderr = log
logging.basicConfig(stream=log, level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")

root = Path("results/benchmarks")
collect_runtimes(
    sorted(root.rglob("*.tsv")), snakemake.output.table, snakemake.output.figure, root=root
)
