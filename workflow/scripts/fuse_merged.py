"""Snakemake wrapper of cubeseg.projection.merged.label_merged (rule fuse_merged): a merged
cloud's viewpoints fused into its labelled LAZ (docs/plots.md).

input:  cloud (the merged LAS/LAZ), labeled (each viewpoint's
        results/labeled/{model}/{viewpoint}.laz), spherical (each viewpoint's
        results/spherical/{viewpoint}.parquet), ground (the cloud's ground file, or none)
output: laz (results/labeled/{model}/{plot}.laz)
params: stations (the viewpoints' names), settings (cubeseg.projection.fuse.PlotSettings)
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.projection.fuse import PlotSettings  # noqa: E402
from cubeseg.projection.merged import label_merged  # noqa: E402

label_merged(
    list(snakemake.params.stations),
    list(snakemake.input.labeled),
    list(snakemake.input.spherical),
    snakemake.input.cloud,
    snakemake.output.laz,
    PlotSettings(**dict(snakemake.params.settings)),
    ground=(list(snakemake.input.ground) or [None])[0],
)
