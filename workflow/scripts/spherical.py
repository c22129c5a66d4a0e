"""Rule ``spherical``: one scan file -> ``results/spherical/{scan}.parquet`` (paper Eq. 1-3).

Expects ``input.scan`` (LAS/LAZ/E57/PTX), ``output.parquet``, ``log[0]`` and
``params.settings``: a dict of :func:`cubeseg.projection.spherical.write_spherical` keyword
arguments (``origin``, ``yaw_deg``, ``color``, ``scan_index`` from the scan's
config entry, ``min_range`` from ``projection``) and ``threads`` (LAZ decompression
threads); the scan name is the ``scan`` wildcard.
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.memory import keep_freed_memory  # noqa: E402
from cubeseg.projection.spherical import write_spherical  # noqa: E402

keep_freed_memory()  # a job process of its own: fewer fresh pages per chunk (see _io)
write_spherical(
    snakemake.input.scan,
    snakemake.output.parquet,
    scan_name=snakemake.wildcards.scan,
    threads=int(snakemake.threads),
    **dict(snakemake.params.settings),
)
