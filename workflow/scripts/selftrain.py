"""Snakemake wrapper of rule `selftrain`: a teacher's checked labels of some scans -> a
self-trained U-Net checkpoint (cubeseg.segmentation.selftrain.train_selftrain)."""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.segmentation.selftrain import train_selftrain  # noqa: E402

train_selftrain(
    snakemake.input.teacher,
    list(snakemake.input.faces),
    list(snakemake.input.labeled),
    snakemake.output.model,
    settings=dict(snakemake.params.settings),
    name=snakemake.wildcards.selfmodel,
    label_faces=list(snakemake.input.label_faces),
    threads=snakemake.threads,
    log_csv=snakemake.output.log_csv,
)
