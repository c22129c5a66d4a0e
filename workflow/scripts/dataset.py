"""Snakemake wrapper of rule `dataset`: photo set -> training set (cubeseg.segmentation.dataset.build_dataset)."""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.segmentation.dataset import build_dataset  # noqa: E402

build_dataset(
    snakemake.input.photos,
    snakemake.output.dataset,
    augment=snakemake.params.augment,
    seed=snakemake.params.seed,
)
