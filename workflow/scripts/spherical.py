"""Rule ``spherical``: one scan file -> ``results/spherical/{scan}.parquet`` (paper Eq. 1-3).

Expects ``input.scan`` (LAS/LAZ/E57/PTX), ``output.parquet``, ``log[0]`` and
``params.settings``: the fields of :class:`cubeseg.projection.spherical.SphericalSettings`
(``origin``, ``yaw_deg``, ``color``, ``scan_index``, ``bad_points`` from the scan's config
entry, ``min_range`` from ``projection``); ``input.pose`` (optional: a synthetic station
written in a plot frame, or the folder of a merged cloud's viewpoints, holding
``{scan}.pose.json``) gives the origin and yaw instead; the rule's ``threads`` decompress
LAZ; the scan name is the ``scan`` wildcard.
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from pathlib import Path  # noqa: E402

from cubeseg.memory import keep_freed_memory  # noqa: E402
from cubeseg.projection.spherical import SphericalSettings, write_spherical  # noqa: E402

keep_freed_memory()  # a job process of its own: fewer fresh pages per chunk (see _io)
pose = snakemake.input.get("pose") or None
if pose is not None and Path(pose).is_dir():  # a merged cloud's viewpoints: one file each
    pose = Path(pose) / f"{snakemake.wildcards.scan}.pose.json"
write_spherical(
    snakemake.input.scan,
    snakemake.output.parquet,
    SphericalSettings.from_config(dict(snakemake.params.settings), pose_file=pose),
    scan_name=snakemake.wildcards.scan,
    threads=int(snakemake.threads),
)
