# Plots of several stations (docs/plots.md): each station is a scan of its own up to its
# labelled LAZ; here the stations' labels become one plot cloud with one set of instances.


rule fuse:
    input:
        labeled=lambda wildcards: [
            f"results/labeled/{wildcards.model}/{s}.laz"
            for s in PLOTS[wildcards.plot].stations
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
    wildcard_constraints:
        plot=_alternatives(STATION_PLOTS),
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


# --- Merged clouds through virtual stations ------------------------------------------------


rule merge_plot:
    input:
        scans=lambda wildcards: [
            scan_source(Wildcards(scan=s)) for s in PLOTS[wildcards.plot].stations
        ],
    output:
        laz="results/plots/{plot}.merged.laz",
    log:
        "results/logs/merge_plot/{plot}.log",
    benchmark:
        "results/benchmarks/merge_plot/{plot}.tsv"
    wildcard_constraints:
        plot=_alternatives(MERGED_OF),
    conda:
        "../envs/cubeseg.yaml"
    threads: 1
    resources:
        mem_mb=mem_mb_for("fuse"),
        runtime=runtime_for("fuse"),
    params:
        stations=lambda wildcards: list(PLOTS[wildcards.plot].stations),
    script:
        "../scripts/merge_plot.py"


rule viewpoints:
    input:
        cloud=lambda wildcards: PLOTS[wildcards.plot].merged,
    output:
        poses=directory("results/plots/{plot}/viewpoints"),
    log:
        "results/logs/viewpoints/{plot}.log",
    benchmark:
        "results/benchmarks/viewpoints/{plot}.tsv"
    wildcard_constraints:
        plot=_alternatives(MERGED),
    conda:
        "../envs/cubeseg.yaml"
    threads: 1
    resources:
        mem_mb=mem_mb_for("viewpoints", file_points("cloud")),
        runtime=runtime_for("viewpoints", file_points("cloud")),
    params:
        stations=lambda wildcards: list(PLOTS[wildcards.plot].stations),
        height_m=lambda wildcards: PLOTS[wildcards.plot].viewpoint_height_m,
    script:
        "../scripts/viewpoints.py"


rule fuse_merged:
    input:
        cloud=lambda wildcards: PLOTS[wildcards.plot].merged,
        labeled=lambda wildcards: [
            f"results/labeled/{wildcards.model}/{s}.laz"
            for s in PLOTS[wildcards.plot].stations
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
    wildcard_constraints:
        plot=_alternatives(MERGED),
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
        "../scripts/fuse_merged.py"
