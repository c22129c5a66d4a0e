"""Snakemake wrapper of rule `selftrain`: a teacher's checked labels of some scans -> a
self-trained U-Net checkpoint (cubeseg.segmentation.selftrain.train_selftrain)."""

from cubeseg.io.files import log_to_file

log_to_file(snakemake.log[0])  # first: from here on a killed Snakemake stops this job

from cubeseg.segmentation.selftrain import train_selftrain  # noqa: E402

# Each training scan's labelled copies: the teacher's, then those that must agree with it.
n = len(snakemake.params.agree_with)
agree = list(snakemake.input.agree)
labeled = [[t, *agree[i * n : (i + 1) * n]] for i, t in enumerate(snakemake.input.labeled)]

train_selftrain(
    snakemake.input.teacher,
    list(snakemake.input.faces),
    labeled,
    snakemake.output.model,
    settings=dict(snakemake.params.settings),
    name=snakemake.wildcards.selfmodel,
    label_faces=list(snakemake.input.label_faces),
    threads=snakemake.threads,
    log_csv=snakemake.output.log_csv,
)
