# Synthetic inputs: a procedural forest scanned by a simulated TLS, and photos of other forests.


rule synthetic_scan:
    output:
        laz="results/scans/{scan}.laz",
    params:
        settings=lambda wildcards: dict(SCANS[wildcards.scan].settings),
    log:
        "results/logs/synthetic_scan/{scan}.log",
    benchmark:
        "results/benchmarks/synthetic_scan/{scan}.tsv"
    threads: 2
    resources:
        mem_mb=2000,
    conda:
        "../envs/cubeseg.yaml"
    script:
        "../scripts/synthetic_scan.py"


rule synthetic_photos:
    output:
        photos=directory("results/photos/{photoset}"),
    params:
        settings=lambda wildcards: dict(PHOTOS[wildcards.photoset].settings),
    log:
        "results/logs/synthetic_photos/{photoset}.log",
    benchmark:
        "results/benchmarks/synthetic_photos/{photoset}.tsv"
    threads: 2
    resources:
        mem_mb=2000,
    conda:
        "../envs/cubeseg.yaml"
    script:
        "../scripts/synthetic_photos.py"
