# Local runs (make run, `snakemake -c2`, the tests): Snakemake reads this profile by itself,
# as it lies in profiles/default beside the Snakefile ("Using workflow specific profile
# profiles/default" in the log). A cluster run replaces it: --workflow-profile profiles/slurm
# (docs/cluster.md).
#
# Each rule declares threads, mem_mb and runtime (minutes) itself, from its input's size
# (workflow/rules/common.smk); locally only threads limit what runs at once, as before.
# To also keep the jobs running at once within a memory budget, give it on the command
# line: `snakemake -c2 --resources mem_mb=8000` (a job asking more is cut to the budget
# and runs alone).

# Every core when none is given (make run passes -c$(CORES), 2 by default).
cores: all
# A failed job's log is printed with its error.
show-failed-logs: true
