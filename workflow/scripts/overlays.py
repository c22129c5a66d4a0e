"""Rule overlays: face images with the predicted and the ground-truth stems tinted."""

import logging
import sys

from cubeseg.report import write_overlays

log = open(snakemake.log[0], "w")
sys.stderr = log
logging.basicConfig(stream=log, level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")

write_overlays(
    snakemake.input.faces,
    snakemake.input.predictions,
    snakemake.output.overlays,
    threshold=snakemake.params.threshold,
)
