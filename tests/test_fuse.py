"""A plot of several stations fused into one labelled cloud (cubeseg.projection.fuse,
cubeseg.io.lasplot; docs/plots.md)."""

from __future__ import annotations

import json
from pathlib import Path

import laspy
import numpy as np
import pytest
from evaluate_helpers import write_labeled_laz

from cubeseg.errors import ConfigError, FormatError
from cubeseg.io.lasplot import STATION_DIMENSION, STATIONS_VLR, write_plot_las
from cubeseg.projection.fuse import PlotSettings, fuse_probabilities


def test_fusion_averages_the_stations_in_each_cube_and_keeps_unlabelled_cubes_nan() -> None:
    xyz = np.array([[0.01, 0.01, 0.01], [0.02, 0.03, 0.04], [0.04, 0.01, 0.02],
                    [1.0, 1.0, 1.0], [2.0, 2.0, 2.0], [np.nan, np.nan, np.nan]])  # fmt: skip
    prob = np.array([0.9, 0.8, 0.1, 0.3, np.nan, 0.7], dtype=np.float32)
    fused = fuse_probabilities(xyz, prob, 0.05)
    assert fused.dtype == np.float32
    np.testing.assert_allclose(fused[:3], (0.9 + 0.8 + 0.1) / 3, rtol=1e-6)
    assert fused[3] == pytest.approx(0.3)
    assert np.isnan(fused[4])  # a cube no view labelled
    assert fused[5] == pytest.approx(0.7)  # an invalid point keeps its own value
    np.testing.assert_array_equal(fuse_probabilities(xyz, prob, 0.0), prob)  # 0: no fusion


def test_the_nearer_station_outweighs_the_farther_by_its_density() -> None:
    rng = np.random.default_rng(0)
    near = rng.random((40, 3)) * 0.05  # 40 points of one cube from the near station
    far = rng.random((3, 3)) * 0.05  # 3 from the far one
    xyz = np.vstack([near, far])
    prob = np.r_[np.full(40, 0.9), np.full(3, 0.1)].astype(np.float32)
    fused = fuse_probabilities(xyz, prob, 0.05)
    assert np.all(fused >= 0.5) and fused[-1] == pytest.approx((40 * 0.9 + 0.3) / 43, rel=1e-5)


def _bincount_means(xyz: np.ndarray, prob: np.ndarray, voxel_m: float) -> np.ndarray:
    """The cube means by np.unique and np.bincount (the fusion's first implementation)."""
    out = prob.copy()
    rows = np.flatnonzero(np.isfinite(xyz).all(axis=1))
    cells = np.floor(xyz[rows] / voxel_m).astype(np.int64)
    _, inverse = np.unique(cells, axis=0, return_inverse=True)
    p = out[rows].astype(np.float64)
    ok = np.isfinite(p)
    sums = np.bincount(inverse.ravel(), weights=np.where(ok, p, 0.0))
    counts = np.bincount(inverse.ravel(), weights=ok.astype(np.float64))
    with np.errstate(invalid="ignore", divide="ignore"):
        out[rows] = (sums / counts)[inverse.ravel()].astype(np.float32)
    return out


@pytest.mark.parametrize("block", [7, 1 << 20])
def test_the_cube_means_are_a_bincount_s_bit_for_bit(monkeypatch, block: int) -> None:
    """Each cube summed in row order, in float64, also where its rows span blocks."""
    import cubeseg.projection.fuse as fuse

    monkeypatch.setattr(fuse, "_BLOCK", block)
    rng = np.random.default_rng(4)
    xyz = rng.random((3000, 3)) * [0.6, 0.4, 0.3] - 0.2  # about 30 points per cube
    xyz[rng.random(3000) < 0.05] = np.nan
    prob = rng.random(3000).astype(np.float32)
    prob[rng.random(3000) < 0.3] = np.nan
    prob[:40] = np.nan  # and cubes with no labelled point
    xyz[:40] = [5.0, 5.0, 5.0]
    fused = fuse_probabilities(xyz, prob, 0.05)
    assert fused.tobytes() == _bincount_means(xyz, prob, 0.05).tobytes()
    assert np.isnan(fused[:40]).all()


def test_a_cloud_of_too_many_cubes_for_the_sort_s_keys_is_refused() -> None:
    xyz = np.array([[0.0, 0.0, 0.0], [1e6, 1e6, 1e6]])
    with pytest.raises(ValueError, match="too many for 2 points"):
        fuse_probabilities(xyz, np.ones(2, np.float32), 0.001)


def test_bad_fusion_settings_name_the_key() -> None:
    with pytest.raises(ConfigError, match="fusion.voxel_m"):
        PlotSettings(voxel_m=-1)
    with pytest.raises(ConfigError, match="reprojection.threshold"):
        PlotSettings(threshold=2)


def _station(path: Path, xyz: np.ndarray, label: np.ndarray) -> Path:
    n = len(xyz)
    return write_labeled_laz(
        path, xyz, label, gt_label=label, tree_id=np.where(label == 1, 7, 0),
        classification=np.full(n, 5, np.uint8), stem_instance=label.astype(np.uint32),
    )  # fmt: skip


def test_the_plot_laz_keeps_every_point_and_field_of_every_station(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    a = _station(
        tmp_path / "a.laz", rng.random((50, 3)) * 5, (rng.random(50) < 0.3).astype(np.uint8)
    )
    b = _station(tmp_path / "b.laz", rng.random((30, 3)) * 5 + 1, np.zeros(30, np.uint8))
    label = np.r_[np.zeros(50), np.ones(30)].astype(np.uint8)
    cols = {"stem_prob": np.linspace(0, 1, 80, dtype=np.float32), "stem_label": label,
            "stem_instance": label.astype(np.uint32) * 3}  # fmt: skip
    out = tmp_path / "plot.laz"
    n = write_plot_las([a, b], out, cols, ["sa", "sb"],
                       las_classes={"enabled": True, "stem": 64, "stem_legacy": 5})  # fmt: skip
    assert n == 80
    las = laspy.read(str(out))
    src = [laspy.read(str(p)) for p in (a, b)]
    assert len(las.points) == 80
    np.testing.assert_array_equal(las[STATION_DIMENSION], np.r_[np.zeros(50), np.ones(30)])
    np.testing.assert_allclose(las.x, np.r_[src[0].x, src[1].x])
    np.testing.assert_array_equal(las.gt_label, np.r_[src[0].gt_label, src[1].gt_label])
    np.testing.assert_array_equal(las.stem_label, label)
    np.testing.assert_array_equal(las.stem_instance, label * 3)
    np.testing.assert_allclose(las.stem_prob, cols["stem_prob"])
    np.testing.assert_array_equal(las.classification, np.where(label == 1, 64, 1))
    vlr = las.header.vlrs.get_by_id(STATIONS_VLR[0], [STATIONS_VLR[1]])[0]
    assert json.loads(vlr.record_data) == ["sa", "sb"]


def test_stations_of_different_formats_are_refused_naming_both(tmp_path: Path) -> None:
    a = _station(tmp_path / "a.laz", np.zeros((3, 3)), np.zeros(3, np.uint8))
    b = write_labeled_laz(tmp_path / "b.laz", np.zeros((3, 3)), np.zeros(3, np.uint8))
    cols = {"stem_label": np.zeros(6, np.uint8)}
    with pytest.raises(FormatError, match=r"a\.laz and .*b\.laz.*share a point format and fields"):
        write_plot_las([a, b], tmp_path / "p.laz", cols, ["a", "b"])
    assert not (tmp_path / "p.laz").exists()


def test_stations_that_overlap_no_other_are_refused_before_any_job(tmp_path: Path) -> None:
    from cubeseg.io.lasplot import check_stations_overlap

    a = _station(tmp_path / "a.laz", np.array([[0, 0, 0], [10, 10, 1.0]]), np.zeros(2, np.uint8))
    b = _station(tmp_path / "b.laz", np.array([[5, 5, 0], [15, 15, 1.0]]), np.zeros(2, np.uint8))
    far = _station(
        tmp_path / "c.laz", np.array([[500, 0, 0], [510, 9, 1.0]]), np.zeros(2, np.uint8)
    )
    check_stations_overlap("p", ["a", "b"], [a, b])
    with pytest.raises(ConfigError, match=r"plots\.p: station 'c' .* overlaps no other station"):
        check_stations_overlap("p", ["a", "b", "c"], [a, b, far])
    check_stations_overlap("p", ["a", "x"], [a, tmp_path / "missing.laz"])  # left to its job
