"""Snakemake wrapper of cubeseg.io.lasplot.write_plot_las (rule merge_plot): a plot's
stations merged into one cloud, without station dimension (a merged cloud as a user hands
it over; docs/plots.md).

input:  scans (the plot's stations' LAS/LAZ, in the plot frame, in station order)
output: laz (results/plots/{plot}.merged.laz)
params: stations (the station names)
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.io.lasplot import write_plot_las  # noqa: E402

write_plot_las(
    list(snakemake.input.scans),
    snakemake.output.laz,
    {},
    list(snakemake.params.stations),
    station_dimension=False,
)
