"""Snakemake wrapper of cubeseg.reproject.label_scan (rule reproject).

input:  scan (source scan), parquet (results/spherical/{scan}.parquet),
        faces (results/faces/{scan}.zarr), predictions (results/predictions/{model}/{scan}.zarr)
output: laz (results/labeled/{model}/{scan}.laz)
params: settings (config reprojection: mode, depth_tolerance, threshold, neighbours),
        read (the scan's reader settings; only scan_index is used here)
"""

from cubeseg._io import log_to_file
from cubeseg.reproject import label_scan

log_to_file(snakemake.log[0])
label_scan(
    snakemake.input.parquet,
    snakemake.input.faces,
    snakemake.input.predictions,
    snakemake.input.scan,
    snakemake.output.laz,
    scan_index=dict(snakemake.params.read).get("scan_index"),
    **snakemake.params.settings,
)
