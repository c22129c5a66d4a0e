"""Snakemake wrapper of cubeseg.inventory.inventory_metrics.write_inventory_metrics (rule inventory_metrics).

input:  inventories (one CSV per (model, scan), peers' included), truth (the tree tables)
params: models, scans, truths (tree table per item, None without), scanners (the scanner
        position of each item's scan; a plot's centre), ranges (the range scored around each
        item's origin: a plot's evaluation.plot_range_m), settings (detection_range_m,
        match_distance_m)
output: metrics (results/inventory_metrics.csv)
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.inventory.inventory_metrics import write_inventory_metrics  # noqa: E402

entries = [
    {"model": m, "scan": s, "inventory": inv, "truth": t, "scanner": o, "detection_range_m": r}
    for m, s, inv, t, o, r in zip(
        snakemake.params.models,
        snakemake.params.scans,
        snakemake.input.inventories,
        snakemake.params.truths,
        snakemake.params.scanners,
        snakemake.params.ranges,
        strict=True,
    )
]
write_inventory_metrics(entries, snakemake.output.metrics, **dict(snakemake.params.settings))
