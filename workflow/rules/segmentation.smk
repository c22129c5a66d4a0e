# Paper sections 2.2, 2.3 and 3.1: training sets, U-Net training, inference, reprojection.


rule dataset:
    input:
        photos=dataset_photos,
    output:
        dataset=directory("results/datasets/{dataset}"),
    log:
        "results/logs/dataset/{dataset}.log",
    benchmark:
        "results/benchmarks/dataset/{dataset}.tsv"
    conda:
        "../envs/cubeseg.yaml"
    threads: 1
    resources:
        mem_mb=mem_mb_for("dataset", photo_count),
        runtime=runtime_for("dataset", photo_count),
    params:
        augment=lambda wildcards: DATASETS[wildcards.dataset]["augment"],
        seed=lambda wildcards: DATASETS[wildcards.dataset]["seed"],
    script:
        "../scripts/dataset.py"


rule train:
    input:
        dataset="results/datasets/{dataset}",
        weights=encoder_weights_file,
    output:
        model="results/models/{dataset}.pt",
        log_csv="results/models/{dataset}.log.csv",
        curve=report(
            "results/models/{dataset}.curve.png",
            caption="../report/curve.rst",
            category="Training",
            labels={"dataset": "{dataset}"},
        ),
    log:
        "results/logs/train/{dataset}.log",
    benchmark:
        "results/benchmarks/train/{dataset}.tsv"
    conda:
        "../envs/segmentation.yaml"
    threads: 2
    resources:
        mem_mb=mem_mb_for("train"),
        runtime=runtime_for("train", training_work),
    params:
        settings=config["model"],
    script:
        "../scripts/train.py"


rule infer:
    input:
        model=network_checkpoint,
        faces="results/faces/{scan}.zarr",
        ground=ground_for_infer,
    output:
        predictions=directory("results/predictions/{net}/{scan}.zarr"),
    log:
        "results/logs/infer/{net}/{scan}.log",
    benchmark:
        "results/benchmarks/infer/{net}/{scan}.tsv"
    # the networks' labels feed the self-training: inference and reprojection go before
    # the self-training, which goes before the inventories, overlays and figures, so that
    # every scan's selftrain job can start as soon as possible (docs/cluster.md)
    priority: 2
    conda:
        "../envs/segmentation.yaml"
    # one thread: on two the network is hardly faster (the job's mean load was 100-105 %),
    # and its probabilities are the same bit for bit
    threads: 1
    resources:
        mem_mb=mem_mb_for("infer", face_pixels),
        runtime=runtime_for("infer", face_pixels),
    params:
        settings=config["inference"],
    script:
        "../scripts/infer.py"


rule selftrain:
    input:
        unpack(selftrain_inputs),
    output:
        model="results/models/{selfmodel}/{heldout}.pt",
        log_csv="results/models/{selfmodel}/{heldout}.log.csv",
    log:
        "results/logs/selftrain/{selfmodel}/{heldout}.log",
    benchmark:
        "results/benchmarks/selftrain/{selfmodel}/{heldout}.tsv"
    priority: 1
    conda:
        "../envs/segmentation.yaml"
    # one thread: the scans' jobs run side by side (a step on 2 threads is only 1.44x
    # faster), and the checkpoints are the same with any -c
    threads: 1
    resources:
        mem_mb=mem_mb_for("selftrain"),
        runtime=runtime_for("selftrain", selftrain_work),
    params:
        settings=selftrain_settings,
        agree_with=selftrain_agree,
    script:
        "../scripts/selftrain.py"


rule color_baseline_train:
    input:
        photos=baseline_photos,
    output:
        model="results/models/color_baseline.npz",
    log:
        "results/logs/color_baseline_train.log",
    benchmark:
        "results/benchmarks/color_baseline_train.tsv"
    conda:
        "../envs/cubeseg.yaml"
    threads: 1
    resources:
        mem_mb=mem_mb_for("color_baseline_train", photo_count),
        runtime=runtime_for("color_baseline_train", photo_count),
    params:
        settings={"bins": config["evaluation"]["color_baseline_bins"]},
    script:
        "../scripts/color_baseline_train.py"


rule color_baseline_predict:
    input:
        model="results/models/color_baseline.npz",
        faces="results/faces/{scan}.zarr",
    output:
        predictions=directory("results/predictions/color_baseline/{scan}.zarr"),
    log:
        "results/logs/color_baseline_predict/{scan}.log",
    benchmark:
        "results/benchmarks/color_baseline_predict/{scan}.tsv"
    conda:
        "../envs/cubeseg.yaml"
    threads: 1
    resources:
        mem_mb=mem_mb_for("color_baseline_predict", face_pixels),
        runtime=runtime_for("color_baseline_predict", face_pixels),
    script:
        "../scripts/color_baseline_predict.py"


rule reproject:
    input:
        scan=scan_source,
        parquet="results/spherical/{scan}.parquet",
        faces="results/faces/{scan}.zarr",
        predictions=model_predictions,
        ground=ground_for_reproject,
    output:
        laz="results/labeled/{model}/{scan}.laz",
    log:
        "results/logs/reproject/{model}/{scan}.log",
    benchmark:
        "results/benchmarks/reproject/{model}/{scan}.tsv"
    priority: 2
    conda:
        (
            "../envs/pdal.yaml"
            if config["reprojection"]["engine"] == "pdal"
            else "../envs/cubeseg.yaml"
        )
    # one thread: the job's mean load on two was 110-118 %, and a 2-thread job cannot start
    # while a 1-thread selftrain job holds one of two cores
    threads: 1
    resources:
        mem_mb=mem_mb_for("reproject", spherical_points),
        runtime=runtime_for("reproject", spherical_points),
    params:
        settings=config["reprojection"],
        read=scan_read_settings,
        forbid_ground=forbid_ground,
        refinement=refinement_settings,
    script:
        "../scripts/reproject.py"
