"""Snakemake wrapper of cubeseg.segmentation.baseline.train_color_baseline (rule color_baseline_train).

input:  photos (a photo-set folder with images/ and masks/)
params: settings: {"bins": config evaluation.color_baseline_bins}
output: model (results/models/color_baseline.npz)
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.segmentation.baseline import train_color_baseline  # noqa: E402

train_color_baseline(
    snakemake.input.photos, snakemake.output.model, **dict(snakemake.params.settings)
)
