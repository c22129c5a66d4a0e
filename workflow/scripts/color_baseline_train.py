"""Snakemake wrapper of cubeseg.baseline.train_color_baseline (rule color_baseline_train).

input:  photos (a photo-set folder with images/ and masks/)
params: settings: {"bins": 32} (optional)
output: model (results/models/color_baseline.npz)
"""

import logging
import sys

from cubeseg.baseline import train_color_baseline

log = open(snakemake.log[0], "w")
sys.stderr = log
logging.basicConfig(stream=log, level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
train_color_baseline(
    snakemake.input.photos, snakemake.output.model, **snakemake.params.get("settings", {})
)
