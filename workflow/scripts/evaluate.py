"""Snakemake wrapper of cubeseg.evaluation.evaluate.evaluate_all (rule evaluate).

input:  labeled: one item per (dataset, scan); faces, predictions: one item per (dataset,
        scan) with face predictions (all of them without with_images)
params: datasets, scans: parallel lists naming the labeled items; origins (optional): the
        scanner position [x, y, z] of each item's scan (config origin of path scans);
        with_images (optional): per labeled item, whether it has faces and predictions
        (false for a peer such as 3DFin: image IoU NaN);
        plots (optional): plot name -> its stations (a plot's item has one faces and one
        predictions store per station); plot_range_m: the range scored around a plot's centre;
        settings: config["evaluation"] plus threshold (reprojection.threshold)
output: metrics (results/metrics.csv), image_iou (results/image_iou.csv)
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.evaluation.evaluate import EvalSettings, evaluate_all, make_entries  # noqa: E402

entries = make_entries(
    list(snakemake.params.datasets),
    list(snakemake.params.scans),
    list(snakemake.input.labeled),
    list(snakemake.input.faces),
    list(snakemake.input.predictions),
    snakemake.params.get("origins"),
    snakemake.params.get("with_images"),
    snakemake.params.get("plots"),
    snakemake.params.get("plot_range_m"),
)
evaluate_all(
    entries,
    snakemake.output.metrics,
    snakemake.output.image_iou,
    EvalSettings.from_config(snakemake.params.settings),
)
