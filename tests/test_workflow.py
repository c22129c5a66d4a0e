"""The Snakemake DAG: dry runs of the shipped configs and the whole method end to end on the
tiny synthetic configuration (config/test.yaml), as CI runs it."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import zarr

REPO = Path(__file__).resolve().parents[1]
SNAKEMAKE = [sys.executable, "-m", "snakemake"]
METRIC_COLUMNS = [
    "dataset", "scan", "trees", "tp", "fp", "fn", "partial", "precision", "recall", "f1",
    "strict_tp", "strict_fp", "strict_fn", "strict_f1",
    "image_iou_min", "image_iou_mean", "image_iou_max", "point_iou",
    "paper_fp", "paper_precision", "paper_f1",
    "net_tp", "net_fp", "net_fn", "net_partial", "net_precision", "net_recall", "net_f1",
    "net_strict_tp", "net_strict_fp", "net_strict_fn", "net_strict_f1", "net_point_iou",
    "net_paper_fp", "net_paper_precision", "net_paper_f1",
]  # fmt: skip


def snakemake(workdir: Path, *args: str, configfile: Path | None = None, check: bool = True):
    cmd = [*SNAKEMAKE, "-s", str(REPO / "Snakefile"), "-d", str(workdir)]
    if configfile is not None:
        cmd += ["--configfile", str(configfile), "--replace-workflow-config"]
    proc = subprocess.run(
        [*cmd, *args],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        timeout=1800,
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"snakemake {' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}")
    return proc


def planned_rules(proc: subprocess.CompletedProcess) -> set[str]:
    """Rule names in the job-stats table of a dry run."""
    rules = set()
    in_table = False
    for line in proc.stdout.splitlines():
        parts = line.split()
        if parts[:2] == ["job", "count"]:
            in_table = True
            continue
        if in_table and parts[:1] == ["total"]:
            break
        if in_table and len(parts) == 2 and parts[1].isdigit():
            rules.add(parts[0])
    return rules


@pytest.mark.parametrize("config_name", ["config.yaml", "paper.yaml", "test.yaml"])
def test_dry_run_plans_the_whole_method(tmp_path: Path, config_name: str) -> None:
    proc = snakemake(
        tmp_path, "-n", "results/metrics.csv", configfile=REPO / "config" / config_name
    )
    rules = planned_rules(proc)
    expected = {
        "synthetic_scan", "synthetic_photos", "spherical", "cubemap", "dataset", "train",
        "infer", "reproject", "evaluate", "color_baseline_train", "color_baseline_predict",
    }  # fmt: skip
    assert expected <= rules, proc.stdout


def test_default_config_is_found_in_the_working_directory(tmp_path: Path) -> None:
    (tmp_path / "config").mkdir()
    shutil.copy(REPO / "config" / "test.yaml", tmp_path / "config" / "config.yaml")
    proc = snakemake(tmp_path, "-n", "results/metrics.csv")
    assert "synthetic_scan" in planned_rules(proc)


def test_bad_config_fails_before_running_anything(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "scans: {p: {synthetic: {seed: 1, angular_step: 0.5}}}\n"
        "photos: {s: {synthetic: {seed: 2}}}\n"
        "datasets: {d: {photos: s}}\n"
    )
    proc = snakemake(tmp_path, "-n", configfile=bad, check=False)
    assert proc.returncode != 0
    assert "'angular_step' was unexpected" in proc.stdout + proc.stderr
    assert not (tmp_path / "results").exists()


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The whole DAG on config/test.yaml, run once for the tests below."""
    workdir = tmp_path_factory.mktemp("tiny_run")
    snakemake(workdir, "-c2", "results/metrics.csv", configfile=REPO / "config" / "test.yaml")
    return workdir


def test_tiny_run_writes_complete_tables(tiny_run: Path) -> None:
    metrics = pd.read_csv(tiny_run / "results" / "metrics.csv")
    assert list(metrics.columns) == METRIC_COLUMNS
    rows = set(zip(metrics["dataset"], metrics["scan"], strict=True))
    for model in ("dataset1", "dataset2", "dataset2_self_td", "color_baseline"):
        assert (model, "tiny") in rows
        assert (model, "all") in rows
    numeric = metrics.drop(columns=["dataset", "scan"])
    assert not numeric[["trees", "tp", "fp", "fn", "partial"]].isna().any().any()
    assert (metrics["trees"] > 0).all()
    assert (metrics["tp"] + metrics["fn"] == metrics["trees"]).all()
    iou = pd.read_csv(tiny_run / "results" / "image_iou.csv")
    assert list(iou.columns) == ["dataset", "scan", "view", "face", "iou"]
    # one row per model x view x face
    assert len(iou) == 4 * 1 * 4


def test_tiny_run_learns_more_than_all_background(tiny_run: Path) -> None:
    """All-background labels give no TP, f1 0 and point IoU 0: the trained nets must beat it.

    They must also beat labelling every pixel stem, whose IoU per face is the share of stem
    pixels among the face's non-empty pixels: real learning, not a constant answer.
    """
    metrics = pd.read_csv(tiny_run / "results" / "metrics.csv").set_index(["dataset", "scan"])
    faces = zarr.open_group(str(tiny_run / "results" / "faces" / "tiny.zarr"), mode="r")
    gt = np.asarray(faces["gt_mask"]) > 0
    seen = np.asarray(faces["point_index"]) >= 0
    all_stem_iou = float(np.mean([gt[0, f][seen[0, f]].mean() for f in range(gt.shape[1])]))
    assert 0 < all_stem_iou < 0.5
    for model in ("dataset1", "dataset2"):
        row = metrics.loc[(model, "all")]
        assert row["tp"] > 0, row
        assert row["f1"] > 0, row
        assert row["point_iou"] > 0 and not math.isnan(row["point_iou"]), row
        assert row["image_iou_mean"] > all_stem_iou, (row, all_stem_iou)


def test_tiny_run_outputs_exist(tiny_run: Path) -> None:
    res = tiny_run / "results"
    for path in [
        "scans/tiny.laz",
        "spherical/tiny.parquet",
        "faces/tiny.zarr",
        "faces/tiny",
        "photos/tinyphotos/images",
        "datasets/dataset2/manifest.csv",
        "models/dataset1.pt",
        "models/dataset1.log.csv",
        "models/dataset2.curve.png",
        "predictions/dataset1/tiny.zarr",
        "predictions/color_baseline/tiny.zarr",
        "labeled/dataset2/tiny.laz",
        "labeled/color_baseline/tiny.laz",
    ]:
        assert (res / path).exists(), path


def test_tiny_run_writes_the_tree_table(tiny_run: Path) -> None:
    """The synthetic scan's per-tree truth: every tree id of the LAZ has a row."""
    import laspy

    trees = pd.read_csv(tiny_run / "results" / "scans" / "tiny.trees.csv")
    las = laspy.read(tiny_run / "results" / "scans" / "tiny.laz")
    ids = np.unique(np.asarray(las.tree_id))
    assert set(ids[ids > 0]) <= set(trees["tree_id"])
    assert (trees["tree_id"] == np.arange(1, len(trees) + 1)).all()
    stem = np.asarray(las.gt_label) == 1
    counts = np.bincount(np.asarray(las.tree_id)[stem], minlength=len(trees) + 1)[1:]
    np.testing.assert_array_equal(trees["n_stem_points"], counts)
    assert trees["in_plot"].sum() < len(trees)  # the forest goes on beyond the plot


def test_tiny_run_is_cached_and_reruns_only_what_a_change_touches(tiny_run: Path) -> None:
    test_cfg = REPO / "config" / "test.yaml"
    proc = snakemake(tiny_run, "-n", "results/metrics.csv", configfile=test_cfg)
    assert planned_rules(proc) == set(), proc.stdout

    changed = tiny_run / "changed.yaml"
    text = test_cfg.read_text()
    changed.write_text(text + "\nreprojection: {threshold: 0.4}\n")
    proc = snakemake(tiny_run, "-n", "results/metrics.csv", configfile=changed)
    # the teacher's new labels retrain the self-trained model
    assert planned_rules(proc) == {"reproject", "evaluate", "selftrain", "infer"}, proc.stdout

    proc = snakemake(
        tiny_run, "-n", "results/metrics.csv", "--forcerun", "cubemap", configfile=test_cfg
    )
    rules = planned_rules(proc)
    assert {"cubemap", "infer", "reproject", "evaluate"} <= rules, proc.stdout
    assert not rules & {"train", "synthetic_scan", "spherical", "dataset"}, proc.stdout


def test_self_training_never_reads_the_truth(tiny_run: Path, tmp_path: Path) -> None:
    """The scan's gt_label and tree_id scrambled (and so the faces store's gt_mask): the
    teacher's labels, the pseudo-labels and the self-trained model stay the same."""
    import laspy
    import torch

    from cubeseg.segmentation.selftrain import pseudo_masks

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run, symlinks=True)
    res = run / "results"
    self_model = "results/models/dataset2_self_td/all.pt"
    before = pseudo_masks(res / "labeled/dataset2/tiny.laz", res / "faces/tiny.zarr")
    weights = torch.load(run / self_model, weights_only=True)["state_dict"]
    gt_before = np.asarray(zarr.open_group(str(res / "faces/tiny.zarr"), mode="r")["gt_mask"])
    las = laspy.read(res / "scans/tiny.laz")
    rng = np.random.default_rng(0)
    las.gt_label = rng.permutation(np.asarray(las.gt_label))
    las.tree_id = rng.permutation(np.asarray(las.tree_id))
    las.write(res / "scans/tiny.laz")
    test_cfg = REPO / "config" / "test.yaml"
    snakemake(run, "-c2", self_model, "results/labeled/dataset2/tiny.laz", configfile=test_cfg)
    gt_after = np.asarray(zarr.open_group(str(res / "faces/tiny.zarr"), mode="r")["gt_mask"])
    assert not np.array_equal(gt_after, gt_before)  # the truth the DAG saw did change
    after = pseudo_masks(res / "labeled/dataset2/tiny.laz", res / "faces/tiny.zarr")
    np.testing.assert_array_equal(after, before)
    again = torch.load(run / self_model, weights_only=True)["state_dict"]
    assert all(torch.equal(weights[k], again[k]) for k in weights)


def test_a_second_round_learns_from_the_first_with_its_own_steps(
    tiny_run: Path, tmp_path: Path
) -> None:
    """selftrain.rounds 2 with steps [6, 2]: round 2 (model dataset2_self_td2) starts from
    round 1's checkpoint, learns from round 1's labels with 2 steps, and round 1 is not
    retrained."""
    import torch

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run, symlinks=True)
    first = run / "results/models/dataset2_self_td/all.pt"
    mtime = first.stat().st_mtime_ns
    cfg = tmp_path / "rounds.yaml"
    text = (REPO / "config" / "test.yaml").read_text().replace("  steps: 6\n", "  steps: [6, 2]\n")
    assert "steps: [6, 2]" in text
    cfg.write_text(text.replace("selftrain:\n", "selftrain:\n  rounds: 2\n", 1))
    second = "results/models/dataset2_self_td2/all.pt"
    proc = snakemake(run, "-n", second, configfile=cfg)
    assert planned_rules(proc) == {"selftrain"}, proc.stdout
    snakemake(run, "-c2", second, configfile=cfg)
    assert first.stat().st_mtime_ns == mtime
    settings = torch.load(run / second, weights_only=False)["settings"]["selftrain"]
    assert settings["steps"] == 2
    assert settings["teacher"] == "results/models/dataset2_self_td/all.pt"
    # round 1's labels, where dataset1's agree (selftrain.agree_with: every other dataset)
    assert settings["labeled"] == [
        ["results/labeled/dataset2_self_td/tiny.laz", "results/labeled/dataset1/tiny.laz"]
    ]
    assert torch.load(first, weights_only=False)["settings"]["selftrain"]["steps"] == 6


def test_real_e57_scan_runs_through_the_dag(tmp_path: Path) -> None:
    """A user's scan file (the real E57 of tests/data) goes through spherical, cubemap and
    reprojection (with the colour baseline) to a labelled LAZ keeping every point."""
    import laspy

    e57 = REPO / "tests" / "data" / "e57-pump" / "pumpAVisualReferenceImage.e57"
    cfg = tmp_path / "e57.yaml"
    cfg.write_text(
        f"scans:\n  pump: {{path: '{e57}'}}\n"
        "photos:\n  p: {synthetic: {seed: 3, count: 4, width: 64, height: 48}}\n"
        "datasets:\n  d: {photos: p}\n"
        "projection: {face_size: 64, faces: [px, py, nx, ny, pz, nz]}\n"
    )
    snakemake(tmp_path, "-c2", "results/labeled/color_baseline/pump.laz", configfile=cfg)
    faces = zarr.open_group(str(tmp_path / "results" / "faces" / "pump.zarr"), mode="r")
    assert faces["rgb"].shape == (1, 6, 64, 64, 3)
    assert "gt_mask" not in faces
    las = laspy.read(tmp_path / "results" / "labeled" / "color_baseline" / "pump.laz")
    assert len(las.points) == 155_201
    assert {"stem_prob", "stem_label", "n_views"} <= set(las.point_format.extra_dimension_names)
    assert int(np.asarray(las.n_views).min()) == 1  # six faces: every valid point is seen
