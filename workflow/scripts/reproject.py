"""Snakemake wrapper of cubeseg.projection.reproject.label_scan (rule reproject).

input:  scan (source scan), parquet (results/spherical/{scan}.parquet),
        faces (results/faces/{scan}.zarr), predictions (results/predictions/{model}/{scan}.zarr),
        ground (results/ground/{scan}.parquet, when ground.forbid_stem)
output: laz (results/labeled/{model}/{scan}.laz)
params: settings (config reprojection: mode, depth_tolerance, threshold, neighbours, engine,
        las_classes),
        read (the scan's reader settings; only scan_index is used here),
        forbid_ground (config ground.forbid_stem), refinement (config refinement or None)
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg import kernels  # noqa: E402
from cubeseg.projection.reproject import ReprojectSettings, label_scan  # noqa: E402

kernels.set_num_threads(int(snakemake.threads))

label_scan(
    snakemake.input.parquet,
    snakemake.input.faces,
    snakemake.input.predictions,
    snakemake.input.scan,
    snakemake.output.laz,
    ReprojectSettings.from_config(
        snakemake.params.settings,
        forbid_ground=snakemake.params.forbid_ground,
        refinement=snakemake.params.refinement,
    ),
    scan_index=dict(snakemake.params.read).get("scan_index"),
    ground_parquet=snakemake.input.get("ground") or None,
)
