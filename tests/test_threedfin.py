"""The 3DFin peer: the real dendromatics in its own environment (.venv-3dfin, `make env-3dfin`)
on a small constructed plot, its labelled LAZ and tree table, and its rows in the evaluation."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import laspy
import numpy as np
import pandas as pd
import pytest
from evaluate_helpers import blank_images

from cubeseg.errors import ConfigError
from cubeseg.evaluation.evaluate import EvalSettings, evaluate_all, make_entries
from cubeseg.inventory.table import INVENTORY_COLUMNS
from cubeseg.io.pose import quaternion_to_matrix
from cubeseg.io.stores import write_ground_file
from cubeseg.peers import threedfin_runner
from cubeseg.peers.threedfin import (
    check_peer_python,
    label_scan_threedfin,
    resolve_peer_python,
    scanner_to_file_frame,
)
from cubeseg.projection.spherical import to_scanner_frame, write_spherical

REPO = Path(__file__).resolve().parents[1]
PEER_PYTHON = REPO / ".venv-3dfin" / "bin" / "python"
#: (x, y, radius) of the constructed stems; the scanner stands at the origin.
TREES = [(4.0, 1.0, 0.12), (-3.0, 5.0, 0.18), (2.0, -6.0, 0.25), (-6.0, -3.0, 0.15)]
SLOPE = 0.05  # ground z = SLOPE * x


@pytest.fixture(scope="module")
def peer_python() -> Path:
    """The peer interpreter; `make test` builds it, so it is missing only outside `make`."""
    if not PEER_PYTHON.exists():
        message = f"{PEER_PYTHON} is missing: run `make env-3dfin` (make test does it)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    return PEER_PYTHON


def _plot(
    seed: int = 0, *, trees: bool = True, half: float = 12.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 2 half x 2 half m sloping plot seen from the origin: ground at 5 cm, the near half of
    each stem at 1 cm (8 m tall) and a crown of scattered points above it."""
    rng = np.random.default_rng(seed)
    g = np.arange(-half, half, 0.05)
    gx, gy = (a.ravel() + rng.uniform(-0.02, 0.02, a.size) for a in np.meshgrid(g, g))
    parts = [np.column_stack([gx, gy, SLOPE * gx + 0.02 * rng.standard_normal(gx.size)])]
    gt, tid = [np.zeros(gx.size)], [np.zeros(gx.size)]
    for k, (x, y, r) in enumerate(TREES if trees else [], start=1):
        towards = math.atan2(-y, -x)
        a, z = np.meshgrid(
            towards + np.arange(-np.pi / 2, np.pi / 2, 0.01 / r), np.arange(0, 8, 0.01)
        )
        a, z = a.ravel(), z.ravel()
        noise = 0.003 * rng.standard_normal((2, a.size))
        stem = np.column_stack(
            [x + r * np.cos(a) + noise[0], y + r * np.sin(a) + noise[1], SLOPE * x + z]
        )
        crown = rng.normal(size=(20_000, 3)) * [1.5, 1.5, 1.0] + [x, y, SLOPE * x + 9.0]
        parts += [stem, crown]
        gt += [np.ones(len(stem)), np.zeros(len(crown))]
        tid += [np.full(len(stem), k), np.full(len(crown), k)]
    return np.concatenate(parts), np.concatenate(gt), np.concatenate(tid)


def _write_scan(path: Path, xyz: np.ndarray, gt: np.ndarray, tid: np.ndarray) -> Path:
    """A LAZ like the synthetic scans: point format 7 with colour, gt_label and tree_id."""
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.scales = np.full(3, 0.001)
    header.offsets = np.zeros(3)
    header.add_extra_dims(
        [laspy.ExtraBytesParams("gt_label", np.uint8), laspy.ExtraBytesParams("tree_id", np.int32)]
    )
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz.T
    # grey that varies (a single colour is refused as no colour at all; 3DFin uses no colour)
    grey = (100 + np.arange(len(xyz)) % 50) * 257
    las.red = las.green = las.blue = grey.astype(np.uint16)
    las.gt_label = gt.astype(np.uint8)
    las.tree_id = tid.astype(np.int32)
    las.write(str(path))
    return path


@pytest.fixture(scope="module")
def peer_run(peer_python: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """3DFin run once on the constructed plot through the rule's library function."""
    d = tmp_path_factory.mktemp("threedfin")
    xyz, gt, tid = _plot()
    scan = _write_scan(d / "plot.laz", xyz, gt, tid)
    write_spherical(scan, d / "plot.parquet", scan_name="plot")
    laz, csv = d / "labeled" / "3dfin" / "plot.laz", d / "inventory" / "3dfin" / "plot.csv"
    ground = d / "ground.parquet"  # the constructed terrain, as the ground rule would give it
    write_ground_file(ground, tid == 0, np.zeros(len(tid), np.float32), method="test", params={})
    summary = label_scan_threedfin(
        d / "plot.parquet", scan, laz, csv, python=peer_python,
        las_classes={"enabled": True}, ground_parquet=ground,
    )  # fmt: skip
    return {
        "dir": d,
        "scan": scan,
        "laz": laz,
        "csv": csv,
        "summary": summary,
        "gt": gt,
        "tid": tid,
    }


def test_labelled_laz_keeps_every_point_and_carries_the_label_dimensions(peer_run):
    src, out = laspy.read(str(peer_run["scan"])), laspy.read(str(peer_run["laz"]))
    assert len(out.points) == len(src.points) == peer_run["summary"]["n_points"]
    for name in ("X", "Y", "Z", "red", "gt_label", "tree_id"):
        assert np.array_equal(np.asarray(out[name]), np.asarray(src[name])), name
    dims = {d.name: d.dtype for d in out.point_format.extra_dimensions}
    assert dims["stem_label"] == np.uint8 and dims["stem_instance"] == np.uint32
    assert dims["stem_prob"] == np.float32 and dims["threedfin_z0"] == np.float32
    label, inst = np.asarray(out.stem_label), np.asarray(out.stem_instance)
    assert ((inst > 0) == (label == 1)).all()
    prob = np.asarray(out.stem_prob)
    given = np.isfinite(prob)  # NaN: invalid points (within min_range), not given to 3DFin
    assert given.sum() == peer_run["summary"]["n_given"] > 0.999 * len(prob)
    assert np.array_equal(prob[given], label[given].astype(np.float32))
    # 3DFin's stem points are the constructed stems, each instance one of them
    gt, tid = peer_run["gt"], peer_run["tid"]
    assert gt[label == 1].mean() > 0.99
    assert (label[gt == 1] == 1).mean() > 0.9
    for k in np.unique(inst[inst > 0]):
        assert len(np.unique(tid[inst == k])) == 1
    # z0 is 3DFin's height above its own ground: ~0 on the ground, the stems reach 8 m
    z0 = np.asarray(out.threedfin_z0)
    assert abs(np.nanmedian(z0[gt == 0][: len(z0) // 2])) < 0.05
    assert 7.5 < np.nanmax(z0[label == 1]) < 8.1


def test_labelled_laz_has_the_las_classes(peer_run):
    """3DFin's stems 64, the ground file's ground 2, the rest 1; the source's class kept."""
    import las_independent

    got = las_independent.read(peer_run["laz"])
    label = got.points["stem_label"]
    want = np.where(label == 1, 64, np.where(peer_run["tid"] == 0, 2, 1))
    np.testing.assert_array_equal(got.classification(), want)
    assert set(np.unique(want)) == {1, 2, 64}
    assert not got.points["source_classification"].any()  # the scan's classes were all 0
    floats = {d.name: d for d in got.extra if d.data_type == 9}
    assert set(floats) == {"stem_prob", "threedfin_z0"}
    assert all(np.isnan(d.no_data) for d in floats.values())


def test_tree_table_rows_are_the_stem_instances(peer_run):
    table = pd.read_csv(peer_run["csv"])  # empty cells (no DBH, no reason) read as NaN
    assert tuple(table.columns) == INVENTORY_COLUMNS
    inst = np.asarray(laspy.read(str(peer_run["laz"])).stem_instance)
    ids, counts = np.unique(inst[inst > 0], return_counts=True)
    assert list(table["tree_id"]) == list(ids) == [1, 2, 3, 4]
    assert list(table["n_stem_points"]) == list(counts)
    assert set(table["dbh_method"]) == {"3dfin"}
    assert table["fit_residual_m"].isna().all() and table["mean_stem_prob"].isna().all()
    for _, row in table.iterrows():
        x, y, r = min(TREES, key=lambda t: math.hypot(t[0] - row.x, t[1] - row.y))
        assert math.hypot(row.x - x, row.y - y) < 0.05  # 3DFin's locator at 1.3 m
        assert row.z == pytest.approx(SLOPE * x + 1.3, abs=0.1)
        assert math.hypot(row.base_x - x, row.base_y - y) < 0.03
        assert row.base_z == pytest.approx(SLOPE * x, abs=0.05)
        assert row.distance_m == pytest.approx(math.hypot(row.x, row.y), abs=1e-5)
        assert 7.5 < row.seen_height_m < 8.1
        assert row.fit_points > 80 and 150 < row.arc_deg < 230  # the near half is seen
        if np.isfinite(row.dbh_m):
            assert row.dbh_m == pytest.approx(2 * r, abs=0.02) and pd.isna(row.dbh_reason)
        else:
            assert row.dbh_reason.startswith("3DFin's check rejected")
    assert table["dbh_m"].notna().sum() == peer_run["summary"]["n_dbh"] >= 3


def test_evaluation_scores_the_peer_beside_a_network(peer_run, tmp_path):
    faces, pred = blank_images(tmp_path / "f.zarr", tmp_path / "p.zarr")
    laz = peer_run["laz"]
    entries = make_entries(
        ["dataset1", "3dfin"], ["plot", "plot"], [laz, laz], [faces], [pred],
        with_images=[True, False],
    )  # fmt: skip
    assert entries[1]["faces"] is None and entries[1]["predictions"] is None
    metrics_csv, images_csv = tmp_path / "metrics.csv", tmp_path / "image_iou.csv"
    evaluate_all(entries, metrics_csv, images_csv, EvalSettings(detection_range_m=15.0))
    m = pd.read_csv(metrics_csv).set_index(["dataset", "scan"])
    peer = m.loc[("3dfin", "plot")]
    assert peer.trees == 4 and peer.tp == 4 and peer.fp == 0 and peer.strict_tp == 4
    assert peer.recall == 1.0 and peer.strict_f1 == 1.0 and peer.point_iou > 0.85
    assert math.isnan(peer.image_iou_mean) and math.isnan(m.loc[("3dfin", "all")].image_iou_mean)
    assert m.loc[("dataset1", "plot")].image_iou_mean == pytest.approx(1.0)
    assert set(pd.read_csv(images_csv)["dataset"]) == {"dataset1"}


def test_a_plot_without_stems_gives_no_tree_and_no_failure(peer_python, tmp_path):
    xyz, gt, tid = _plot(1, trees=False, half=6.0)
    scan = _write_scan(tmp_path / "bare.laz", xyz, gt, tid)
    write_spherical(scan, tmp_path / "bare.parquet", scan_name="bare")
    laz, csv = tmp_path / "bare_3dfin.laz", tmp_path / "bare.csv"
    summary = label_scan_threedfin(tmp_path / "bare.parquet", scan, laz, csv, python=peer_python)
    assert summary["status"] == "no_trees" and summary["n_trees"] == 0
    assert not np.asarray(laspy.read(str(laz)).stem_label).any()
    assert csv.read_text().strip() == ",".join(INVENTORY_COLUMNS)


def test_a_missing_interpreter_says_which_key_and_how_to_install(tmp_path):
    xyz, gt, tid = _plot(2, trees=False, half=1.0)
    scan = _write_scan(tmp_path / "s.laz", xyz[:1000], gt[:1000], tid[:1000])
    write_spherical(scan, tmp_path / "s.parquet", scan_name="s")
    with pytest.raises(ConfigError, match=r"peers\.threedfin\.python.*make env-3dfin"):
        label_scan_threedfin(
            tmp_path / "s.parquet", scan, tmp_path / "o.laz", tmp_path / "o.csv",
            python=tmp_path / "no-venv" / "bin" / "python",
        )  # fmt: skip
    assert not (tmp_path / "o.laz").exists() and not (tmp_path / "o.csv").exists()
    with pytest.raises(ConfigError, match=r"\.venv-3dfin/bin/python"):
        resolve_peer_python(".venv-3dfin/bin/python", tmp_path)


def test_an_interpreter_without_dendromatics_is_refused():
    # this environment's own Python: numpy, no dendromatics
    with pytest.raises(ConfigError, match=r"no dendromatics package.*make env-3dfin"):
        check_peer_python(sys.executable)


def test_the_peer_environment_holds_what_3dfin_installs(peer_python):
    found = check_peer_python(peer_python)
    assert found["dendromatics"] == threedfin_runner.DENDROMATICS_VERSION
    assert found["dendroptimized"] is not None


def test_table_positions_go_back_to_the_scan_files_frame():
    rng = np.random.default_rng(3)
    p_file = rng.uniform(-20, 20, (50, 3))
    q = rng.normal(size=4)
    pose = {"rotation": list(q / np.linalg.norm(q)), "translation": [100.0, 200.0, 5.0]}
    rot = quaternion_to_matrix(q)
    origin, yaw = [1.0, -2.0, 0.5], 25.0
    local = (p_file - pose["translation"]) @ rot  # R^T (p - t), as the readers undo a pose
    scanner = np.column_stack(to_scanner_frame(*local.T, origin, yaw))
    back = scanner_to_file_frame(scanner, origin, yaw, pose)
    assert np.allclose(back, p_file, atol=1e-9)
    assert np.allclose(scanner_to_file_frame(scanner), scanner)


def test_docs_list_3dfins_defaults_with_their_values(repo_root):
    text = (repo_root / "docs" / "threedfin.md").read_text()
    for section, params in threedfin_runner.DEFAULTS.items():
        for name, value in params.items():
            shown = str(value).lower() if isinstance(value, bool) else f"{value:g}"
            assert f"| `{name}` | {shown} |" in text, f"{section}.{name} = {value}"


def test_the_dag_adds_the_peer_to_the_evaluation_when_enabled(peer_python, tmp_path):
    cfg = tmp_path / "peer.yaml"
    cfg.write_text(json.dumps({"peers": {"threedfin": {"enabled": True}}}))
    base = [sys.executable, "-m", "snakemake", "-s", str(REPO / "Snakefile"), "-d", str(tmp_path)]
    test_yaml = str(REPO / "config" / "test.yaml")

    def dry_run(*configfiles: str) -> str:
        cmd = [*base, "--configfile", *configfiles, "-n", "results/metrics.csv"]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        return proc.stdout

    on = dry_run(test_yaml, str(cfg))
    assert "rule threedfin:" in on and "results/labeled/3dfin/tiny.laz" in on
    assert "threedfin" not in dry_run(test_yaml)


def test_a_plot_of_two_stations_is_given_to_3dfin_as_one_merged_cloud(peer_python, tmp_path):
    """The constructed plot's points split between two stations (one at the origin, one
    3 m away, each file in the plot frame): 3DFin runs once on their merged cloud and finds
    the four trees; the plot's LAZ keeps every point of both, in station order."""
    from cubeseg.peers.threedfin_plot import label_plot_threedfin
    from cubeseg.projection.spherical import SphericalSettings

    xyz, gt, tid = _plot(seed=3)
    half = np.arange(len(xyz)) % 2 == 0
    scans, sphericals = [], []
    for i, (part, origin) in enumerate(((half, (0.0, 0.0, 0.0)), (~half, (3.0, 0.0, 0.0)))):
        scan = _write_scan(tmp_path / f"st{i}.laz", xyz[part], gt[part], tid[part])
        sph = tmp_path / f"st{i}.parquet"
        write_spherical(scan, sph, SphericalSettings(origin=origin), scan_name=f"st{i}")
        scans.append(scan)
        sphericals.append(sph)
    laz, csv = tmp_path / "plot.laz", tmp_path / "plot.csv"
    summary = label_plot_threedfin(
        ["st0", "st1"], scans, sphericals, laz, csv, python=peer_python,
        las_classes={"enabled": True},
    )  # fmt: skip
    assert summary["n_points"] == len(xyz) and summary["n_trees"] == len(TREES)
    las = laspy.read(str(laz))
    n0 = int(half.sum())
    np.testing.assert_array_equal(las.station, np.r_[np.zeros(n0), np.ones(len(xyz) - n0)])
    np.testing.assert_allclose(las.x, np.r_[xyz[half, 0], xyz[~half, 0]], atol=1e-3)
    table = pd.read_csv(csv)
    for x, y, _ in TREES:  # every tree found where it stands, in the plot frame
        assert np.hypot(table["x"] - x, table["y"] - y).min() < 0.3
