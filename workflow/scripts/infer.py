"""Snakemake wrapper of rule `infer`: faces store -> predictions store (cubeseg.infer.predict_faces)."""

import logging
import sys

from cubeseg.infer import predict_faces

log = open(snakemake.log[0], "w")
sys.stderr = log
logging.basicConfig(stream=log, level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
predict_faces(
    snakemake.input.model,
    snakemake.input.faces,
    snakemake.output.predictions,
    **dict(snakemake.params.settings),
    threads=snakemake.threads,
)
