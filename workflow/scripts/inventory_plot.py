"""Snakemake wrapper of cubeseg.inventory.inventory.write_plot_inventory (rule inventory_plot).

input:  labeled (results/labeled/{model}/{plot}.laz: every station's points, in station
        order, with the station dimension), ground (each station's
        results/ground/{station}.parquet), spherical (each station's
        results/spherical/{station}.parquet; its metadata: the scanner's position)
output: csv (results/inventory/{model}/{plot}.csv), gpkg (results/inventory/{model}/{plot}.gpkg)
params: settings (config inventory, without the scoring keys)
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.inventory.inventory import write_plot_inventory  # noqa: E402

write_plot_inventory(
    snakemake.input.labeled,
    list(snakemake.input.ground),
    list(snakemake.input.spherical),
    snakemake.output.csv,
    snakemake.output.gpkg,
    **dict(snakemake.params.settings),
)
