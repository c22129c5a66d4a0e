"""Snakemake wrapper of rule `train`: training set -> U-Net checkpoint (cubeseg.segmentation.train.train_model)."""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.segmentation.train import TrainSettings, train_model  # noqa: E402

train_model(
    snakemake.input.dataset,
    snakemake.output.model,
    TrainSettings.from_config(dict(snakemake.params.settings)),
    threads=snakemake.threads,
    log_csv=snakemake.output.log_csv,
    curve_png=snakemake.output.curve,
)
