"""Snakemake wrapper of cubeseg.projection.fuse.label_plot (rule fuse).

input:  labeled (each station's results/labeled/{model}/{station}.laz, in station order),
        spherical (each station's results/spherical/{station}.parquet),
        ground (each station's results/ground/{station}.parquet, or none)
output: laz (results/labeled/{model}/{plot}.laz)
params: stations (the plot's station names), settings (the fields of
        cubeseg.projection.fuse.PlotSettings)
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.projection.fuse import PlotSettings, label_plot  # noqa: E402

label_plot(
    list(snakemake.params.stations),
    list(snakemake.input.labeled),
    list(snakemake.input.spherical),
    snakemake.output.laz,
    PlotSettings(**dict(snakemake.params.settings)),
    grounds=list(snakemake.input.ground) or None,
)
