# SLURM (snakemake-executor-plugin-slurm, docs/cluster.md):
#   snakemake --workflow-profile profiles/slurm results/metrics.csv
# It replaces profiles/default. Run it on a login node, in a checkout on a file system that
# the compute nodes share, with the same Python environment (.venv) visible on them.
# Each job goes to sbatch with the rule's threads (--cpus-per-task), mem_mb (--mem) and
# runtime (-t, minutes), which the rules compute from their inputs' size; a failed job is
# tried again (retries) with more memory and time (attempt 2, 3).
executor: slurm
# At most this many jobs queued or running at once.
jobs: 100
default-resources:
  # Only for a rule that declares none (every rule of cubeseg declares both).
  mem_mb: 2000
  runtime: 60
  # Where your cluster needs them, name them here (sbatch -p / -A):
  # slurm_partition: "YOUR_PARTITION"
  # slurm_account: "YOUR_ACCOUNT"
retries: 2
# Outputs written on a compute node may take a while to appear on the login node.
latency-wait: 60
rerun-incomplete: true
keep-going: true
show-failed-logs: true
# SLURM's own log of each job: .snakemake/slurm_logs/rule_NAME/WILDCARDS/JOBID.log
slurm-keep-successful-logs: false
