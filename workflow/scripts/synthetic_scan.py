"""Snakemake wrapper: simulate a TLS scan of a procedural forest plot (LAZ)."""

import logging
import sys

from cubeseg.synthetic import write_synthetic_scan

log = open(snakemake.log[0], "w")
sys.stderr = log
logging.basicConfig(stream=log, level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
write_synthetic_scan(snakemake.output.laz, threads=snakemake.threads, **snakemake.params.settings)
