"""Snakemake wrapper: render a synthetic photo set with stem masks."""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.synthetic import PhotoSettings, write_synthetic_photos  # noqa: E402

write_synthetic_photos(
    snakemake.output.photos, PhotoSettings(**snakemake.params.settings), threads=snakemake.threads
)
