"""Snakemake wrapper of rule `dataset`: photo set -> training set (cubeseg.dataset.build_dataset)."""

import logging
import sys

from cubeseg.dataset import build_dataset

log = open(snakemake.log[0], "w")
sys.stderr = log
logging.basicConfig(stream=log, level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
build_dataset(
    snakemake.input.photos,
    snakemake.output.dataset,
    augment=snakemake.params.augment,
    seed=snakemake.params.seed,
)
