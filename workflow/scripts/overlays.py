"""Rule overlays: face images with the predicted and the ground-truth stems tinted."""

from cubeseg.evaluation.report import write_overlays
from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])

write_overlays(
    snakemake.input.faces,
    snakemake.input.predictions,
    snakemake.output.overlays,
    threshold=snakemake.params.threshold,
)
