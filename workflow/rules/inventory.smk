# Tree inventory per (model, scan): stem positions and DBH (docs/inventory.md), scored
# against the synthetic scans' tree tables.


rule inventory:
    input:
        labeled="results/labeled/{model}/{scan}.laz",
        ground="results/ground/{scan}.parquet",
        spherical="results/spherical/{scan}.parquet",
    output:
        csv="results/inventory/{model}/{scan}.csv",
        gpkg="results/inventory/{model}/{scan}.gpkg",
    log:
        "results/logs/inventory/{model}/{scan}.log",
    benchmark:
        "results/benchmarks/inventory/{model}/{scan}.tsv"
    conda:
        "../envs/cubeseg.yaml"
    threads: 1
    resources:
        mem_mb=mem_mb_for("inventory", spherical_points),
        runtime=runtime_for("inventory", spherical_points),
    params:
        settings=inventory_settings(),
    script:
        "../scripts/inventory.py"


rule inventory_plot:
    input:
        labeled="results/labeled/{model}/{plot}.laz",
        ground=lambda wildcards: [
            f"results/ground/{s}.parquet" for s in PLOTS[wildcards.plot].stations
        ],
        spherical=lambda wildcards: [
            f"results/spherical/{s}.parquet" for s in PLOTS[wildcards.plot].stations
        ],
    output:
        csv="results/inventory/{model}/{plot}.csv",
        gpkg="results/inventory/{model}/{plot}.gpkg",
    log:
        "results/logs/inventory/{model}/{plot}.log",
    benchmark:
        "results/benchmarks/inventory/{model}/{plot}.tsv"
    wildcard_constraints:
        plot=_alternatives(STATION_PLOTS),
    conda:
        "../envs/cubeseg.yaml"
    threads: 1
    resources:
        mem_mb=mem_mb_for("inventory", plot_points),
        runtime=runtime_for("inventory", plot_points),
    params:
        settings=inventory_settings(),
    script:
        "../scripts/inventory_plot.py"


rule inventory_merged:
    input:
        labeled="results/labeled/{model}/{plot}.laz",
        ground=lambda wildcards: ground_of(PLOTS[wildcards.plot].stations[0]),
        spherical=lambda wildcards: [
            f"results/spherical/{s}.parquet" for s in PLOTS[wildcards.plot].stations
        ],
    output:
        csv="results/inventory/{model}/{plot}.csv",
        gpkg="results/inventory/{model}/{plot}.gpkg",
    log:
        "results/logs/inventory/{model}/{plot}.log",
    benchmark:
        "results/benchmarks/inventory/{model}/{plot}.tsv"
    wildcard_constraints:
        plot=_alternatives(MERGED),
    conda:
        "../envs/cubeseg.yaml"
    threads: 1
    resources:
        mem_mb=mem_mb_for("inventory", file_points("labeled")),
        runtime=runtime_for("inventory", file_points("labeled")),
    params:
        settings=inventory_settings(),
    script:
        "../scripts/inventory_merged.py"


rule inventory_metrics:
    input:
        inventories=[f"results/inventory/{m}/{s}.csv" for m, s in INVENTORY_PAIRS],
        truth=[scan_truth(u) for u in UNITS if scan_truth(u)],
    output:
        metrics=report(
            "results/inventory_metrics.csv",
            caption="../report/inventory_metrics.rst",
            category="Tables",
        ),
    log:
        "results/logs/inventory_metrics.log",
    conda:
        "../envs/cubeseg.yaml"
    threads: 1
    resources:
        mem_mb=mem_mb_for("inventory_metrics"),
        runtime=runtime_for("inventory_metrics"),
    params:
        models=[m for m, s in INVENTORY_PAIRS],
        scans=[s for m, s in INVENTORY_PAIRS],
        truths=[scan_truth(s) for m, s in INVENTORY_PAIRS],
        scanners=[scan_origin(s) for m, s in INVENTORY_PAIRS],
        ranges=[scoring_range(s) for m, s in INVENTORY_PAIRS],
        settings=inventory_scoring(),
    script:
        "../scripts/inventory_metrics.py"


rule inventory_figures:
    input:
        inventories=expand("results/inventory/{{model}}/{unit}.csv", unit=figure_units),
        truth=[scan_truth(u) for u in UNITS if scan_truth(u)],
    output:
        plot_map=report(
            "results/inventory/{model}/plot_map.png",
            caption="../report/inventory_map.rst",
            category="Inventory",
            subcategory="{model}",
        ),
        dbh=report(
            "results/inventory/{model}/dbh_scatter.png",
            caption="../report/inventory_dbh.rst",
            category="Inventory",
            subcategory="{model}",
        ),
    log:
        "results/logs/inventory_figures/{model}.log",
    wildcard_constraints:
        model=_alternatives(MODELS + INVENTORY_PEERS),
    conda:
        "../envs/cubeseg.yaml"
    threads: 1
    resources:
        mem_mb=mem_mb_for("inventory_figures"),
        runtime=runtime_for("inventory_figures"),
    params:
        scans=lambda wildcards: figure_units(wildcards),
        truths=lambda wildcards: [scan_truth(u) for u in figure_units(wildcards)],
        scanners=lambda wildcards: [scan_origin(u) for u in figure_units(wildcards)],
        settings=inventory_scoring(),
    script:
        "../scripts/inventory_figures.py"
