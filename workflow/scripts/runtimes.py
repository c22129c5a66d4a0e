"""Rule runtimes: the benchmark files of this config's jobs gathered into one table and chart."""

from cubeseg.evaluation.report import collect_runtimes
from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])

collect_runtimes(
    snakemake.params.benchmarks,
    snakemake.output.table,
    snakemake.output.figure,
    root=snakemake.params.root,
)
