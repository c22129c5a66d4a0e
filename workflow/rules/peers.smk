# Peers: other stem-segmentation methods on the same scans, scored in the same tables.
# 3DFin runs in its own environment (make env-3dfin); see docs/threedfin.md.

if PEERS:
    threedfin_python()  # a missing peer environment stops the run before anything starts


rule threedfin:
    input:
        scan=scan_source,
        parquet="results/spherical/{scan}.parquet",
        ground=ground_for_peer,
    output:
        laz="results/labeled/3dfin/{scan}.laz",
        inventory="results/inventory/3dfin/{scan}.csv",
    log:
        "results/logs/threedfin/{scan}.log",
    benchmark:
        "results/benchmarks/threedfin/{scan}.tsv"
    conda:
        "../envs/cubeseg.yaml"
    threads: 2
    resources:
        mem_mb=mem_mb_for("threedfin", spherical_points),
        runtime=runtime_for("threedfin", spherical_points),
    params:
        python=lambda wildcards: threedfin_python(),
        read=scan_read_settings,
        engine=config["reprojection"]["engine"],
        las_classes=config["reprojection"]["las_classes"],
    script:
        "../scripts/threedfin.py"


rule threedfin_plot:
    input:
        scans=lambda wildcards: [
            scan_source(Wildcards(scan=s)) for s in PLOTS[wildcards.plot].stations
        ],
        spherical=lambda wildcards: [
            f"results/spherical/{s}.parquet" for s in PLOTS[wildcards.plot].stations
        ],
        ground=lambda wildcards: (
            [f"results/ground/{s}.parquet" for s in PLOTS[wildcards.plot].stations]
            if ground_for_peer(Wildcards(scan=PLOTS[wildcards.plot].stations[0]))
            else []
        ),
    output:
        laz="results/labeled/3dfin/{plot}.laz",
        inventory="results/inventory/3dfin/{plot}.csv",
    log:
        "results/logs/threedfin/{plot}.log",
    benchmark:
        "results/benchmarks/threedfin/{plot}.tsv"
    wildcard_constraints:
        plot=_alternatives(STATION_PLOTS),
    conda:
        "../envs/cubeseg.yaml"
    threads: 2
    resources:
        mem_mb=mem_mb_for("threedfin", plot_points),
        runtime=runtime_for("threedfin", plot_points),
    params:
        python=lambda wildcards: threedfin_python(),
        stations=lambda wildcards: list(PLOTS[wildcards.plot].stations),
        las_classes=config["reprojection"]["las_classes"],
    script:
        "../scripts/threedfin_plot.py"


rule threedfin_merged:
    input:
        scan=lambda wildcards: PLOTS[wildcards.plot].merged,
        parquet=lambda wildcards: f"results/spherical/{PLOTS[wildcards.plot].stations[0]}.parquet",
        ground=lambda wildcards: (
            ground_of(PLOTS[wildcards.plot].stations[0])
            if ground_for_peer(Wildcards(scan=PLOTS[wildcards.plot].stations[0]))
            else []
        ),
    output:
        laz="results/labeled/3dfin/{plot}.laz",
        inventory="results/inventory/3dfin/{plot}.csv",
    log:
        "results/logs/threedfin/{plot}.log",
    benchmark:
        "results/benchmarks/threedfin/{plot}.tsv"
    wildcard_constraints:
        plot=_alternatives(MERGED),
    conda:
        "../envs/cubeseg.yaml"
    threads: 2
    resources:
        mem_mb=mem_mb_for("threedfin", file_points("scan")),
        runtime=runtime_for("threedfin", file_points("scan")),
    params:
        python=lambda wildcards: threedfin_python(),
        read={"scan_index": None},
        engine=config["reprojection"]["engine"],
        las_classes=config["reprojection"]["las_classes"],
    script:
        "../scripts/threedfin.py"
