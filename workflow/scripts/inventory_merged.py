"""Snakemake wrapper of cubeseg.inventory.merged.write_merged_inventory (rule
inventory_merged): the tree list of a merged cloud labelled through virtual stations.

input:  labeled (results/labeled/{model}/{plot}.laz, its station dimension: each point's
        viewpoint), ground (the cloud's ground file), spherical (each viewpoint's
        results/spherical/{viewpoint}.parquet; its metadata: the viewpoint's position)
output: csv (results/inventory/{model}/{plot}.csv), gpkg (results/inventory/{model}/{plot}.gpkg)
params: settings (config inventory, without the scoring keys)
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.inventory.merged import write_merged_inventory  # noqa: E402

write_merged_inventory(
    snakemake.input.labeled,
    snakemake.input.ground,
    list(snakemake.input.spherical),
    snakemake.output.csv,
    snakemake.output.gpkg,
    **dict(snakemake.params.settings),
)
