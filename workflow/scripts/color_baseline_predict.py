"""Snakemake wrapper of cubeseg.baseline.predict_color_baseline (rule color_baseline_predict).

input:  model (results/models/color_baseline.npz), faces (results/faces/{scan}.zarr)
output: predictions (results/predictions/color_baseline/{scan}.zarr)
"""

import logging
import sys

from cubeseg.baseline import predict_color_baseline

log = open(snakemake.log[0], "w")
sys.stderr = log
logging.basicConfig(stream=log, level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
predict_color_baseline(snakemake.input.model, snakemake.input.faces, snakemake.output.predictions)
