"""Snakemake wrapper of rule `dataset`: photo set -> training set (cubeseg.dataset.build_dataset)."""

from cubeseg._io import log_to_file
from cubeseg.dataset import build_dataset

log_to_file(snakemake.log[0])
build_dataset(
    snakemake.input.photos,
    snakemake.output.dataset,
    augment=snakemake.params.augment,
    seed=snakemake.params.seed,
)
