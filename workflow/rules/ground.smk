# Ground points and height above ground per scan (docs/ground.md).


rule ground:
    input:
        parquet="results/spherical/{scan}.parquet",
        scan=ground_scan_source,
    output:
        ground="results/ground/{scan}.parquet",
    log:
        "results/logs/ground/{scan}.log",
    benchmark:
        "results/benchmarks/ground/{scan}.tsv"
    conda:
        "../envs/cubeseg.yaml"
    threads: 1
    resources:
        mem_mb=mem_mb_for("ground", spherical_points),
        runtime=runtime_for("ground", spherical_points),
    params:
        settings={
            k: v
            for k, v in config["ground"].items()
            if k not in ("forbid_stem", "mask_faces")
        },
    script:
        "../scripts/ground.py"
