"""Snakemake wrapper: render a synthetic photo set with stem masks."""

import logging
import sys

from cubeseg.synthetic import write_synthetic_photos

log = open(snakemake.log[0], "w")
sys.stderr = log
logging.basicConfig(stream=log, level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
write_synthetic_photos(
    snakemake.output.photos, threads=snakemake.threads, **snakemake.params.settings
)
