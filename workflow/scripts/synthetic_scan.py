"""Snakemake wrapper: simulate a TLS scan of a procedural forest plot (LAZ + tree table)."""

from cubeseg.io.files import log_to_file
from cubeseg.synthetic import ScanSettings, write_synthetic_scan

log_to_file(snakemake.log[0])
write_synthetic_scan(
    snakemake.output.laz,
    ScanSettings.from_config(snakemake.params.settings),
    trees_path=snakemake.output.trees,
    threads=snakemake.threads,
)
