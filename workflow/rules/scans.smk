# Synthetic inputs: a procedural forest scanned by a simulated TLS, and photos of other forests.


rule synthetic_scan:
    output:
        laz="results/scans/{scan}.laz",
        trees="results/scans/{scan}.trees.csv",
        pose="results/scans/{scan}.pose.json",
    log:
        "results/logs/synthetic_scan/{scan}.log",
    benchmark:
        "results/benchmarks/synthetic_scan/{scan}.tsv"
    conda:
        "../envs/synthetic.yaml"
    threads: 2
    resources:
        mem_mb=mem_mb_for("synthetic_scan", synthetic_rays),
        runtime=runtime_for("synthetic_scan", synthetic_rays),
    params:
        settings=lambda wildcards: dict(SCANS[wildcards.scan].settings),
    script:
        "../scripts/synthetic_scan.py"


rule synthetic_photos:
    output:
        photos=directory("results/photos/{photoset}"),
    log:
        "results/logs/synthetic_photos/{photoset}.log",
    benchmark:
        "results/benchmarks/synthetic_photos/{photoset}.tsv"
    conda:
        "../envs/synthetic.yaml"
    threads: 2
    resources:
        mem_mb=mem_mb_for("synthetic_photos", synthetic_photo_pixels),
        runtime=runtime_for("synthetic_photos", synthetic_photo_pixels),
    params:
        settings=lambda wildcards: dict(PHOTOS[wildcards.photoset].settings),
    script:
        "../scripts/synthetic_photos.py"
