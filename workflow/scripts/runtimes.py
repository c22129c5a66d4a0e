"""Rule runtimes: the benchmark files of this config's jobs gathered into one table and chart."""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.evaluation.report import collect_runtimes  # noqa: E402

collect_runtimes(
    snakemake.params.benchmarks,
    snakemake.output.table,
    snakemake.output.figure,
    root=snakemake.params.root,
)
