# The default configuration at the paper's scan resolution: the two synthetic plots scanned at
# 0.04 degrees (about 22 M points each, like the paper's scans) instead of 0.1 degrees. This
# file is merged into config/config.yaml (everything else stays the default: the CPU-sized
# network trained from scratch, 3DFin beside it). Run with
#   snakemake -c2 --configfile=config/paper_scale.yaml results/metrics.csv
# docs/performance.md gives each rule's time and memory on it, and the command that made them.

scans:
  plot1:
    synthetic: {seed: 1, angular_step_deg: 0.04}
  plot2:
    synthetic: {seed: 2, angular_step_deg: 0.04}
