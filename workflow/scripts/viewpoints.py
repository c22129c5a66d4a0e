"""Snakemake wrapper of cubeseg.projection.viewpoints.write_viewpoints (rule viewpoints): the
virtual stations of a merged cloud, chosen from the cloud (docs/plots.md).

input:  cloud (the merged LAS/LAZ)
output: poses (a folder: one {viewpoint}.pose.json per viewpoint)
params: stations (the viewpoints' names), height_m (above the ground)
"""

from pathlib import Path

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.io.files import atomic_output  # noqa: E402
from cubeseg.projection.viewpoints import write_viewpoints  # noqa: E402

with atomic_output(snakemake.output.poses, directory=True) as folder:
    write_viewpoints(
        snakemake.input.cloud,
        [Path(folder) / f"{s}.pose.json" for s in snakemake.params.stations],
        height_m=float(snakemake.params.height_m),
    )
