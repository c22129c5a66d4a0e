"""Snakemake wrapper of cubeseg.segmentation.baseline.predict_color_baseline (rule color_baseline_predict).

input:  model (results/models/color_baseline.npz), faces (results/faces/{scan}.zarr)
output: predictions (results/predictions/color_baseline/{scan}.zarr)
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.segmentation.baseline import predict_color_baseline  # noqa: E402

predict_color_baseline(snakemake.input.model, snakemake.input.faces, snakemake.output.predictions)
