"""Snakemake wrapper: render a synthetic photo set with stem masks."""

from cubeseg.io.files import log_to_file
from cubeseg.synthetic import PhotoSettings, write_synthetic_photos

log_to_file(snakemake.log[0])
write_synthetic_photos(
    snakemake.output.photos, PhotoSettings(**snakemake.params.settings), threads=snakemake.threads
)
