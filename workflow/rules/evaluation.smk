# Paper section 3: tree detection (Table 1) and IoU (Table 2), for every model and scan.


rule evaluate:
    input:
        labeled=expand("results/labeled/{model}/{scan}.laz", model=MODELS, scan=SCANS),
        faces=expand("results/faces/{scan}.zarr", scan=SCANS),
        predictions=expand("results/predictions/{model}/{scan}.zarr", model=MODELS, scan=SCANS),
    output:
        metrics=report(
            "results/metrics.csv", caption="../report/metrics.rst", category="Tables"
        ),
        image_iou=report(
            "results/image_iou.csv", caption="../report/image_iou.rst", category="Tables"
        ),
    params:
        models=MODELS,
        scans=list(SCANS),
        threshold=config["reprojection"]["threshold"],
        settings={k: v for k, v in config["evaluation"].items() if k != "color_baseline"},
    log:
        "results/logs/evaluate.log",
    benchmark:
        "results/benchmarks/evaluate.tsv"
    threads: 1
    resources:
        mem_mb=4000,
    conda:
        "../envs/cubeseg.yaml"
    script:
        "../scripts/evaluate.py"
