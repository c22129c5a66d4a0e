"""Snakemake wrapper of cubeseg.evaluation.report.write_inventory_figures (rule inventory_figures).

input:  inventories (results/inventory/{model}/{scan}.csv, one per scan, in params.scans order)
params: scans, truths (tree table per scan, None without), scanners, settings
        (detection_range_m, match_distance_m)
output: plot_map, dbh (PNG figures)
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.evaluation.report import write_inventory_figures  # noqa: E402

write_inventory_figures(
    snakemake.wildcards.model,
    list(snakemake.params.scans),
    list(snakemake.input.inventories),
    list(snakemake.params.truths),
    list(snakemake.params.scanners),
    snakemake.output.plot_map,
    snakemake.output.dbh,
    **dict(snakemake.params.settings),
)
