# cubeseg: segment coloured TLS scans by cube-map projection and 2D CNNs.
# Run: snakemake -c2 results/metrics.csv   (see README.md)
import os

from snakemake.utils import min_version, validate

min_version("9.0")

# The conda environments (--sdm conda) install cubeseg from this checkout
# (workflow/envs/*.post-deploy.sh); a CUBESEG_SOURCE set beforehand (another checkout, a
# wheel) is kept.
if os.path.isdir(str(workflow.current_basedir)):
    os.environ.setdefault("CUBESEG_SOURCE", str(workflow.current_basedir))

# Job processes inherit this environment: numpy asks no transparent huge pages for its arrays
# (a fresh huge page's first touch cost 25 times a small page's on our machines; see
# cubeseg.memory.JOB_ENVIRONMENT and docs/performance.md). A value set beforehand is kept.
from cubeseg.memory import JOB_ENVIRONMENT

for _name, _value in JOB_ENVIRONMENT.items():
    os.environ.setdefault(_name, _value)


configfile: "config/config.yaml"


validate(config, "workflow/schemas/config.schema.yaml")


report: "workflow/report/workflow.rst"


include: "workflow/rules/common.smk"
include: "workflow/rules/scans.smk"
include: "workflow/rules/projection.smk"
include: "workflow/rules/ground.smk"
include: "workflow/rules/segmentation.smk"
include: "workflow/rules/plots.smk"
include: "workflow/rules/evaluation.smk"
include: "workflow/rules/peers.smk"
include: "workflow/rules/inventory.smk"


rule all:
    input:
        "results/metrics.csv",
        "results/runtimes.csv",
        expand("results/overlays/{model}/{scan}", model=MODELS, scan=SCANS),
        "results/inventory_metrics.csv",
        expand("results/inventory/{model}/{unit}.gpkg", model=MODELS, unit=UNITS),
        expand(
            "results/inventory/{model}/{figure}.png",
            model=[m for m in MODELS + INVENTORY_PEERS if figure_units(Wildcards(m))],
            figure=["plot_map", "dbh_scatter"],
        ),
