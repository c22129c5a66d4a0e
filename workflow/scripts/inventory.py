"""Snakemake wrapper of cubeseg.inventory.inventory.write_inventory (rule inventory).

input:  labeled (results/labeled/{model}/{scan}.laz), ground (results/ground/{scan}.parquet),
        spherical (results/spherical/{scan}.parquet; its metadata: the scanner's position)
output: csv (results/inventory/{model}/{scan}.csv), gpkg (results/inventory/{model}/{scan}.gpkg)
params: settings (config inventory, without the scoring keys)
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.inventory.inventory import write_inventory  # noqa: E402

write_inventory(
    snakemake.input.labeled,
    snakemake.input.ground,
    snakemake.input.spherical,
    snakemake.output.csv,
    snakemake.output.gpkg,
    **dict(snakemake.params.settings),
)
