# Plots of several stations (docs/plots.md): each station is a scan of its own up to its
# labelled LAZ; here the stations' labels become one plot cloud with one set of instances.


def plot_grounds(wildcards):
    """The stations' ground files when the fusion needs them (as the reproject rule does)."""
    stations = PLOTS[wildcards.plot].stations
    if not ground_for_reproject(_Wildcards(wildcards.model, stations[0])):
        return []
    return [f"results/ground/{s}.parquet" for s in stations]


_Wildcards = namedtuple("_Wildcards", "model scan")


rule fuse:
    input:
        labeled=lambda wildcards: [
            f"results/labeled/{wildcards.model}/{s}.laz" for s in PLOTS[wildcards.plot].stations
        ],
        spherical=lambda wildcards: [
            f"results/spherical/{s}.parquet" for s in PLOTS[wildcards.plot].stations
        ],
        ground=plot_grounds,
    output:
        laz="results/labeled/{model}/{plot}.laz",
    log:
        "results/logs/fuse/{model}/{plot}.log",
    benchmark:
        "results/benchmarks/fuse/{model}/{plot}.tsv"
    conda:
        "../envs/cubeseg.yaml"
    threads: 1
    resources:
        mem_mb=mem_mb_for("fuse", plot_points),
        runtime=runtime_for("fuse", plot_points),
    params:
        stations=lambda wildcards: list(PLOTS[wildcards.plot].stations),
        settings=lambda wildcards: {
            "voxel_m": config["fusion"]["voxel_m"],
            "threshold": config["reprojection"]["threshold"],
            "forbid_ground": forbid_ground(wildcards),
            "refinement": refinement_settings(wildcards),
            "las_classes": config["reprojection"]["las_classes"],
        },
    script:
        "../scripts/fuse.py"
