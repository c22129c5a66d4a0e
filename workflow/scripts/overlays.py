"""Rule overlays: face images with the predicted and the ground-truth stems tinted."""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.evaluation.report import write_overlays  # noqa: E402

write_overlays(
    snakemake.input.faces,
    snakemake.input.predictions,
    snakemake.output.overlays,
    threshold=snakemake.params.threshold,
)
