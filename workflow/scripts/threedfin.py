"""Snakemake wrapper of cubeseg.peers.threedfin.label_scan_threedfin (rule threedfin).

input:  scan (source scan), parquet (results/spherical/{scan}.parquet),
        ground (results/ground/{scan}.parquet, when the LAS classes mark ground)
output: laz (results/labeled/3dfin/{scan}.laz), inventory (results/inventory/3dfin/{scan}.csv)
params: python (the peer interpreter, peers.threedfin.python resolved), read (the scan's
        reader settings; only scan_index is used), engine (reprojection.engine),
        las_classes (reprojection.las_classes)
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.peers.threedfin import label_scan_threedfin  # noqa: E402

label_scan_threedfin(
    snakemake.input.parquet,
    snakemake.input.scan,
    snakemake.output.laz,
    snakemake.output.inventory,
    python=snakemake.params.python,
    scan_index=dict(snakemake.params.read).get("scan_index"),
    engine=snakemake.params.engine,
    las_classes=snakemake.params.las_classes,
    ground_parquet=snakemake.input.get("ground") or None,
    threads=snakemake.threads,
)
