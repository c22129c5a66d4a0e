"""Snakemake wrapper of rule `train`: training set -> U-Net checkpoint (cubeseg.train.train_model)."""

import logging
import sys

from cubeseg.train import train_model

log = open(snakemake.log[0], "w")
sys.stderr = log
logging.basicConfig(stream=log, level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
train_model(
    snakemake.input.dataset,
    snakemake.output.model,
    **dict(snakemake.params.settings),
    threads=snakemake.threads,
    log_csv=snakemake.output.log_csv,
    curve_png=snakemake.output.curve,
)
