"""Rule overlays: face images with the predicted and the ground-truth stems tinted."""

from cubeseg._io import log_to_file
from cubeseg.report import write_overlays

log_to_file(snakemake.log[0])

write_overlays(
    snakemake.input.faces,
    snakemake.input.predictions,
    snakemake.output.overlays,
    threshold=snakemake.params.threshold,
)
