"""Snakemake wrapper of rule `infer`: faces store -> predictions store (cubeseg.segmentation.infer.predict_faces)."""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.segmentation.infer import predict_faces  # noqa: E402

predict_faces(
    snakemake.input.model,
    snakemake.input.faces,
    snakemake.output.predictions,
    **dict(snakemake.params.settings),
    threads=snakemake.threads,
    ground_parquet=snakemake.input.get("ground") or None,
)
