# Paper section 2.1: points onto the unit sphere, then onto the cube's faces.


rule spherical:
    input:
        scan=scan_source,
        pose=station_pose,
    output:
        parquet="results/spherical/{scan}.parquet",
    log:
        "results/logs/spherical/{scan}.log",
    benchmark:
        "results/benchmarks/spherical/{scan}.tsv"
    conda:
        "../envs/cubeseg.yaml"
    threads: 2
    resources:
        mem_mb=mem_mb_for("spherical", scan_points),
        runtime=runtime_for("spherical", scan_points),
    params:
        settings=lambda wildcards: {
            **scan_read_settings(wildcards),
            "min_range": config["projection"]["min_range"],
        },
    script:
        "../scripts/spherical.py"


rule cubemap:
    input:
        parquet="results/spherical/{scan}.parquet",
    output:
        zarr=directory("results/faces/{scan}.zarr"),
        previews=directory("results/faces/{scan}"),
    log:
        "results/logs/cubemap/{scan}.log",
    benchmark:
        "results/benchmarks/cubemap/{scan}.tsv"
    conda:
        "../envs/cubeseg.yaml"
    threads: 2
    resources:
        mem_mb=mem_mb_for("cubemap", spherical_points),
        runtime=runtime_for("cubemap", spherical_points),
    params:
        face_size=config["projection"]["face_size"],
        faces=config["projection"]["faces"],
        yaw_offsets_deg=config["projection"]["yaw_offsets_deg"],
    script:
        "../scripts/cubemap.py"
