"""Tests of the ground rule's library: CSF ground, height above ground, the Parquet."""

from __future__ import annotations

import laspy
import numpy as np
import pyarrow.parquet as pq
import pytest

from cubeseg.errors import ConfigError, FormatError
from cubeseg.io.stores import GROUND_SCHEMA, read_ground
from cubeseg.pointcloud.ground import classify_ground, height_above_ground, write_ground
from cubeseg.projection.spherical import SphericalSettings, write_spherical
from cubeseg.synthetic import scan_synthetic, write_synthetic_scan


@pytest.fixture(scope="module")
def scan():
    """A 0.5 deg synthetic scan (about 140 k points) with the true classes."""
    return scan_synthetic(seed=21, angular_step_deg=0.5, threads=2)


def test_csf_finds_the_ground_and_spares_the_stems(scan):
    xyz = np.column_stack([scan["x"], scan["y"], scan["z"]])
    valid = np.ones(len(xyz), bool)
    ground = classify_ground(xyz, valid)
    true = scan["classification"] == 2
    near = np.hypot(scan["x"], scan["y"]) < 15
    recall = (ground & true & near).sum() / (true & near).sum()
    precision = (ground & true).sum() / ground.sum()
    assert recall > 0.95 and precision > 0.8, (recall, precision)
    stem = (scan["gt_label"] == 1) & near
    assert (ground & stem).sum() / stem.sum() < 0.1
    # Invalid points are never ground.
    valid[:1000] = False
    assert not classify_ground(xyz, valid)[:1000].any()


def test_height_above_ground_on_a_known_terrain():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-20, 20, (2, 20000))
    terrain = 0.1 * x - 0.05 * y  # a plane: exact under bilinear interpolation
    z_ground = terrain + rng.normal(0, 0.002, x.size)
    above = rng.uniform(0.2, 10, 2000)
    xyz = np.vstack(
        [
            np.column_stack([x, y, z_ground]),
            np.column_stack([x[:2000], y[:2000], terrain[:2000] + above]),
        ]
    )
    ground = np.r_[np.ones(20000, bool), np.zeros(2000, bool)]
    valid = np.ones(len(xyz), bool)
    valid[-1] = False
    h = height_above_ground(xyz, valid, ground, cell_m=0.5)
    assert h.dtype == np.float32
    # Cell means stand for the cell centres: errors of at most slope x half a cell.
    np.testing.assert_allclose(h[20000:-1], above[:-1], atol=0.05)
    assert np.median(np.abs(h[20000:-1] - above[:-1])) < 0.01
    assert np.isnan(h[-1])
    assert np.all(np.isnan(height_above_ground(xyz, valid, np.zeros(len(xyz), bool))))


def test_methods_and_errors():
    xyz = np.zeros((5, 3))
    valid = np.ones(5, bool)
    assert not classify_ground(xyz, valid, method="none").any()
    cls = np.array([2, 1, 2, 5, 2], np.uint8)
    valid[4] = False
    np.testing.assert_array_equal(
        classify_ground(xyz, valid, method="class2", classification=cls), [1, 0, 1, 0, 0]
    )
    with pytest.raises(ConfigError, match="no LAS classification"):
        classify_ground(xyz, valid, method="class2")
    with pytest.raises(ConfigError, match="expected one of csf, class2, none"):
        classify_ground(xyz, valid, method="pmf")
    with pytest.raises(ConfigError, match="rigidness"):
        classify_ground(np.ones((5, 3)), valid, rigidness=5)


def test_write_ground_parquet_in_scan_order(tmp_path):
    laz = tmp_path / "s.laz"
    write_synthetic_scan(laz, seed=22, angular_step_deg=1.0)
    sph = tmp_path / "s.parquet"
    write_spherical(laz, sph, scan_name="s")
    out = tmp_path / "ground" / "s.parquet"
    summary = write_ground(sph, out)
    table = pq.read_table(out)
    assert table.schema.remove_metadata() == GROUND_SCHEMA
    las = laspy.read(laz)
    assert table.num_rows == len(las.points) == summary["n_points"]
    ground, height = read_ground(out, len(las.points))
    true = np.asarray(las.classification) == 2
    assert (ground & true).sum() > 0.9 * true.sum()
    assert np.nanmedian(np.abs(height[true])) < 0.1
    stem = np.asarray(las.gt_label) == 1
    assert np.nanmedian(height[stem]) > 1.0
    meta = table.schema.metadata
    assert meta[b"cubeseg.ground_method"] == b"csf"
    assert int(meta[b"cubeseg.n_ground"]) == ground.sum()
    # class2 reads the scan's own classes, in the same order.
    out2 = tmp_path / "ground" / "s2.parquet"
    write_ground(sph, out2, scan_path=laz, method="class2")
    np.testing.assert_array_equal(read_ground(out2, len(las.points))[0], true)
    with pytest.raises(FormatError, match="out of step"):
        read_ground(out, len(las.points) + 1)
    with pytest.raises(
        FormatError, match=r"missing\.parquet: cannot be read as Parquet .*the .spherical. rule"
    ):
        write_ground(tmp_path / "missing.parquet", tmp_path / "g.parquet")
    assert not (tmp_path / "g.parquet").exists()


@pytest.mark.parametrize("share", [1.0, 0.7, 0.0])
def test_csf_input_is_packed_in_place_and_restored(monkeypatch, share):
    import cubeseg.pointcloud.ground as gr

    monkeypatch.setattr(gr, "_CHUNK", 7)  # many blocks
    rng = np.random.default_rng(2)
    xyz = rng.normal(size=(100, 3))
    xyz[::9] = np.nan
    before = xyz.copy()
    idx = np.flatnonzero(rng.random(100) < share)
    with gr._packed(xyz, idx) as points:
        np.testing.assert_array_equal(points, before[idx])
        assert points.flags.c_contiguous and points.shape == (idx.size, 3)
    np.testing.assert_array_equal(xyz, before)
    # a read-only array is copied instead
    ro = before.copy()
    ro.flags.writeable = False
    with gr._packed(ro, idx) as points:
        np.testing.assert_array_equal(points, before[idx])


def test_write_ground_with_csf_equals_classify_ground_on_the_parquet(tmp_path):
    # write_ground frees the coordinates while CSF runs (packed in place, invalid points
    # among them: min_range 3 m): the same flags and heights as the library functions on
    # the Parquet's arrays
    from cubeseg.io.stores import open_spherical

    laz = tmp_path / "s.laz"
    write_synthetic_scan(laz, seed=23, angular_step_deg=1.0)
    sph_path = tmp_path / "s.parquet"
    write_spherical(laz, sph_path, SphericalSettings(min_range=3.0), scan_name="s")
    sph = open_spherical(sph_path, columns=("x", "y", "z", "valid"))
    cols = sph.read(("x", "y", "z", "valid"), xyz=True)
    assert 0 < int(np.count_nonzero(~cols["valid"]))
    want = classify_ground(cols["xyz"], cols["valid"])
    write_ground(sph_path, tmp_path / "g.parquet")
    ground, height = read_ground(tmp_path / "g.parquet", sph.n_points)
    np.testing.assert_array_equal(ground, want)
    np.testing.assert_array_equal(height, height_above_ground(cols["xyz"], cols["valid"], want))
    assert ground.any()
