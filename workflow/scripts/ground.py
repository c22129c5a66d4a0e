"""Snakemake wrapper of cubeseg.pointcloud.ground.write_ground (rule ground).

input:  parquet (results/spherical/{scan}.parquet), scan (the scan file; class2 only)
output: ground (results/ground/{scan}.parquet)
params: settings (config ground, without forbid_stem and mask_faces)
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.pointcloud.ground import write_ground  # noqa: E402

write_ground(
    snakemake.input.parquet,
    snakemake.output.ground,
    scan_path=snakemake.input.get("scan") or None,
    **dict(snakemake.params.settings),
)
