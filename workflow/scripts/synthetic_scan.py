"""Snakemake wrapper: simulate a TLS scan of a procedural forest plot (LAZ, tree table and,
when the rule names a ``pose`` output, the station's pose)."""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.synthetic import ScanSettings, write_synthetic_scan  # noqa: E402

write_synthetic_scan(
    snakemake.output.laz,
    ScanSettings.from_config(snakemake.params.settings),
    trees_path=snakemake.output.trees,
    pose_path=snakemake.output.get("pose"),
    threads=snakemake.threads,
)
