"""Snakemake wrapper of cubeseg.peers.threedfin_plot.label_plot_threedfin (rule threedfin_plot).

input:  scans (each station's source LAS/LAZ, in station order), spherical (each station's
        results/spherical/{station}.parquet), ground (each station's ground file, when the
        LAS classes mark ground)
output: laz (results/labeled/3dfin/{plot}.laz), inventory (results/inventory/3dfin/{plot}.csv)
params: python (the peer interpreter), stations (the plot's station names), las_classes
        (reprojection.las_classes)
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.peers.threedfin_plot import label_plot_threedfin  # noqa: E402

label_plot_threedfin(
    list(snakemake.params.stations),
    list(snakemake.input.scans),
    list(snakemake.input.spherical),
    snakemake.output.laz,
    snakemake.output.inventory,
    python=snakemake.params.python,
    threads=snakemake.threads,
    las_classes=snakemake.params.las_classes,
    grounds=list(snakemake.input.ground) or None,
)
