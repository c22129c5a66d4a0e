"""Rule runtimes: the benchmark: files of every rule gathered into one table and chart."""

from pathlib import Path

from cubeseg.evaluation.report import collect_runtimes
from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])

root = Path("results/benchmarks")
collect_runtimes(
    sorted(root.rglob("*.tsv")), snakemake.output.table, snakemake.output.figure, root=root
)
