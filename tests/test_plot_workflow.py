"""A plot of two synthetic stations through the whole DAG (config plots, docs/plots.md):
each station processed as a scan, the labels fused into one plot cloud with one tree list,
the tables scoring the plot."""

from __future__ import annotations

import json
from pathlib import Path

import laspy
import numpy as np
import pandas as pd
import pytest
from test_workflow import snakemake

REPO = Path(__file__).resolve().parents[1]

PLOT_CONFIG = """
scans: {}
plots:
  duo:
    synthetic: {seed: 7, angular_step_deg: 0.5, plot_radius_m: 25.0,
                stations_xy_m: [[0, 0], [6, 3]]}
  duom:
    merged: {plot: duo, viewpoints: 2}
photos:
  tinyphotos:
    synthetic: {seed: 500, count: 32, width: 160, height: 120}
datasets:
  dataset1: {photos: tinyphotos, augment: false}
projection: {face_size: 128, faces: [px, py, nx, ny]}
model:
  {encoder: resnet18, encoder_weights: null, decoder_channels: [64, 32, 16, 16, 8],
   train_size: 96, epochs: 16, batch_size: 8, learning_rate: 0.002}
selftrain: {enabled: false}
inference: {size: native}
evaluation: {color_baseline: false}
"""


@pytest.fixture(scope="module")
def plot_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    workdir = tmp_path_factory.mktemp("plot_run")
    cfg = workdir / "plot.yaml"
    cfg.write_text(PLOT_CONFIG)
    snakemake(
        workdir, "-c2", "results/metrics.csv", "results/inventory_metrics.csv",
        configfile=cfg,
    )  # fmt: skip
    return workdir


def test_the_plot_laz_holds_every_station_point_once(plot_run: Path) -> None:
    res = plot_run / "results"
    stations = [laspy.read(res / "labeled" / "dataset1" / f"duo_{i}.laz") for i in (0, 1)]
    plot = laspy.read(res / "labeled" / "dataset1" / "duo.laz")
    sizes = [len(s.points) for s in stations]
    assert len(plot.points) == sum(sizes)
    np.testing.assert_array_equal(plot.station, np.repeat([0, 1], sizes))
    np.testing.assert_allclose(plot.x[: sizes[0]], stations[0].x)
    np.testing.assert_array_equal(plot.gt_label[sizes[0] :], stations[1].gt_label)
    vlr = plot.header.vlrs.get_by_id("cubeseg", [2801])[0]
    assert json.loads(vlr.record_data) == ["duo_0", "duo_1"]
    # both stations in the plot frame: the poses say where they stood
    pose = json.loads((res / "scans" / "duo_1.pose.json").read_text())
    assert pose["frame"] == "plot" and abs(pose["origin"][0] - 6.0) < 0.05
    # a tree seen from both stations is one instance: its points of both stations share it
    inst = np.asarray(plot.stem_instance)
    tree = np.asarray(plot.tree_id)
    shared = 0
    for t in np.unique(tree[inst > 0]):
        ids = np.unique(inst[(tree == t) & (inst > 0)])
        seen_by = np.unique(np.asarray(plot.station)[(tree == t) & (inst > 0)])
        if len(seen_by) == 2 and len(ids) == 1:
            shared += 1
    assert shared >= 3


def test_the_merged_twin_is_labelled_through_its_viewpoints(plot_run: Path) -> None:
    res = plot_run / "results"
    merged = laspy.read(res / "plots" / "duo.merged.laz")
    plot = laspy.read(res / "labeled" / "dataset1" / "duom.laz")
    assert len(plot.points) == len(merged.points)
    np.testing.assert_allclose(plot.x, merged.x)
    assert "station" not in set(merged.point_format.dimension_names)
    assert set(np.unique(plot.station)) <= {0, 1}
    assert (np.asarray(plot.n_direct) > 0).mean() > 0.5
    poses = sorted((res / "plots" / "duom" / "viewpoints").glob("*.pose.json"))
    assert [p.name for p in poses] == ["duom_v0.pose.json", "duom_v1.pose.json"]


def test_the_tables_score_the_plot_and_every_stations_faces(plot_run: Path) -> None:
    res = plot_run / "results"
    metrics = pd.read_csv(res / "metrics.csv")
    assert set(metrics["scan"]) == {"duo", "duom", "all"}
    row = metrics[(metrics["dataset"] == "dataset1") & (metrics["scan"] == "duo")].iloc[0]
    assert row["trees"] > 0 and row["recall"] > 0.5
    images = pd.read_csv(res / "image_iou.csv")
    assert set(images["scan"]) == {"duo_0", "duo_1", "duom_v0", "duom_v1"}
    inventory = pd.read_csv(res / "inventory_metrics.csv")
    assert "duo" in set(inventory["scan"])
    trees = pd.read_csv(res / "inventory" / "dataset1" / "duo.csv")
    assert len(trees) > 0
