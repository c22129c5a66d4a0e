"""Rule ``cubemap``: ``results/spherical/{scan}.parquet`` -> ``results/faces/{scan}.zarr``.

Expects ``input.parquet``, ``output.zarr`` and ``output.previews`` (PNG folder), ``log[0]``,
``threads`` and ``params.face_size``, ``params.faces``, ``params.yaw_offsets_deg`` (the
``projection`` section of the config); calls :func:`cubeseg.projection.cubemap.write_faces`.
"""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg import kernels  # noqa: E402
from cubeseg.memory import keep_freed_memory  # noqa: E402
from cubeseg.projection.cubemap import write_faces  # noqa: E402

keep_freed_memory()  # a job process of its own: fewer fresh pages per batch (see _io)
kernels.set_num_threads(int(snakemake.threads))
write_faces(
    snakemake.input.parquet,
    snakemake.output.zarr,
    preview_dir=snakemake.output.previews,
    face_size=int(snakemake.params.face_size),
    faces=list(snakemake.params.faces),
    yaw_offsets_deg=list(snakemake.params.yaw_offsets_deg),
)
