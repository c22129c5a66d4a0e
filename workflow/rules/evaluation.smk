# Paper section 3: tree detection (Table 1) and IoU (Table 2), for every model and scan.


rule evaluate:
    input:
        labeled=[f"results/labeled/{m}/{s}.laz" for m, s in EVAL_PAIRS],
        faces=[f"results/faces/{s}.zarr" for m, s in IMAGE_PAIRS],
        predictions=[f"results/predictions/{m}/{s}.zarr" for m, s in IMAGE_PAIRS],
    output:
        metrics=report(
            "results/metrics.csv", caption="../report/metrics.rst", category="Tables"
        ),
        image_iou=report(
            "results/image_iou.csv",
            caption="../report/image_iou.rst",
            category="Tables",
        ),
    log:
        "results/logs/evaluate.log",
    benchmark:
        "results/benchmarks/evaluate.tsv"
    conda:
        "../envs/cubeseg.yaml"
    threads: 1
    resources:
        mem_mb=mem_mb_for("evaluate", largest_labeled_points),
        runtime=runtime_for("evaluate", all_labeled_points),
    params:
        datasets=[m for m, s in EVAL_PAIRS],
        scans=[s for m, s in EVAL_PAIRS],
        origins=[scan_origin(s) for m, s in EVAL_PAIRS],
        with_images=[m in MODELS for m, s in EVAL_PAIRS],
        plots={p: list(e.stations) for p, e in PLOTS.items()},
        plot_range_m=config["evaluation"]["plot_range_m"],
        settings={
            **{
                k: v
                for k, v in config["evaluation"].items()
                if k not in ("color_baseline", "color_baseline_bins", "plot_range_m")
            },
            "threshold": config["reprojection"]["threshold"],
        },
    script:
        "../scripts/evaluate.py"


rule overlays:
    input:
        faces="results/faces/{scan}.zarr",
        predictions=model_predictions,
    output:
        overlays=report(
            directory("results/overlays/{model}/{scan}"),
            patterns=["{name}.png"],
            caption="../report/faces.rst",
            category="Faces",
            subcategory="{model}",
            labels={"model": "{model}", "scan": "{scan}", "face": "{name}"},
        ),
    log:
        "results/logs/overlays/{model}/{scan}.log",
    conda:
        "../envs/cubeseg.yaml"
    threads: 1
    resources:
        mem_mb=mem_mb_for("overlays", face_pixels),
        runtime=runtime_for("overlays", face_pixels),
    params:
        threshold=config["reprojection"]["threshold"],
    script:
        "../scripts/overlays.py"


rule runtimes:
    input:
        metrics="results/metrics.csv",
        overlays=expand("results/overlays/{model}/{scan}", model=MODELS, scan=SCANS),
        inventory="results/inventory_metrics.csv",
    output:
        table=report(
            "results/runtimes.csv",
            caption="../report/runtimes.rst",
            category="Runtimes",
        ),
        figure=report(
            "results/runtimes.png",
            caption="../report/runtimes.rst",
            category="Runtimes",
        ),
    log:
        "results/logs/runtimes.log",
    conda:
        "../envs/cubeseg.yaml"
    threads: 1
    resources:
        mem_mb=mem_mb_for("runtimes"),
        runtime=runtime_for("runtimes"),
    params:
        benchmarks=benchmark_files(),
        root="results/benchmarks",
    script:
        "../scripts/runtimes.py"
