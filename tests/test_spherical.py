"""Tests of the spherical stage (paper Eq. 1-3) and its Parquet output."""

from __future__ import annotations

import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from spherical_fixtures import (
    PTX_FIXTURE,
    PUMP_E57,
    ptx_scan0,
    rz,
    sphere_points,
    write_e57,
    write_las,
    write_ptx,
)

import cubeseg
from cubeseg.errors import ConfigError, EmptyScanError, MissingColorError, ScanReadError
from cubeseg.io import spherical_store
from cubeseg.io.files import sha256_file
from cubeseg.projection import spherical
from cubeseg.projection.spherical import (
    SphericalSettings,
    cartesian_to_spherical,
    spherical_to_cartesian,
    to_scanner_frame,
    write_spherical,
)

PI32 = np.float32(np.pi)
BASE_COLUMNS = ["point_id", "x", "y", "z", "range", "azimuth", "polar", "red", "green", "blue"]


def _nothing_left(out):
    """No output and no temporary sibling left behind."""
    assert not out.exists()
    assert [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}")] == []


# ----------------------------------------------------------------------------- angles


def test_angle_conventions_on_known_points():
    s2 = math.sqrt(2.0)
    pts = np.array(
        [
            [1, 0, 0],  # +x: azimuth 0, horizontal
            [0, 1, 0],  # +y: azimuth +pi/2 (sign kept, unlike the arccos form)
            [0, -1, 0],  # -y: azimuth -pi/2
            [-1, 0, 0],  # -x: azimuth folded onto -pi
            [-1, -1e-12, 0],  # just below -x: close to -pi
            [0, 0, 2],  # up: polar 0
            [0, 0, -3],  # down: polar pi
            [1, 1, s2],  # range 2, azimuth pi/4, polar pi/4
            [1, -1, -s2],  # azimuth -pi/4, polar 3pi/4
        ],
        dtype=np.float64,
    )
    r, az, pol = cartesian_to_spherical(pts[:, 0], pts[:, 1], pts[:, 2])
    assert r.dtype == az.dtype == pol.dtype == np.float32
    np.testing.assert_allclose(r, [1, 1, 1, 1, 1, 2, 3, 2, 2], rtol=1e-6)
    pi = np.pi
    np.testing.assert_allclose(
        az[[0, 1, 2, 3, 4, 7, 8]], [0, pi / 2, -pi / 2, -pi, -pi, pi / 4, -pi / 4], atol=1e-6
    )
    assert az[3] == -PI32
    np.testing.assert_allclose(
        pol[[0, 1, 5, 6, 7, 8]], [pi / 2, pi / 2, 0, pi, pi / 4, 3 * pi / 4], atol=1e-6
    )


def test_azimuth_range_is_half_open_and_zero_range_polar_is_nan():
    x = np.array([-1.0, -1.0, 0.0, -5.0])
    y = np.array([0.0, -0.0, 0.0, 1e-300])
    z = np.zeros(4)
    r, az, pol = cartesian_to_spherical(x, y, z)
    assert np.all(az >= -PI32) and np.all(az < PI32)
    assert r[2] == 0 and np.isnan(pol[2])


def test_to_scanner_frame_origin_and_yaw():
    p_local = np.array([[1.0, 0, 0], [0, 2.0, 1.0]])
    origin = np.array([10.0, 20.0, 5.0])
    p_file = p_local @ rz(30).T + origin
    x, y, z = to_scanner_frame(p_file[:, 0], p_file[:, 1], p_file[:, 2], origin, 30)
    np.testing.assert_allclose(np.stack([x, y, z], 1), p_local, atol=1e-12)


coord = st.floats(-500, 500, allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(
    p=st.lists(st.tuples(coord, coord, coord), min_size=1, max_size=20),
    origin=st.tuples(coord, coord, coord),
    yaw=st.floats(-720, 720, allow_nan=False),
)
def test_property_undo_origin_yaw_then_spherical_round_trip(p, origin, yaw):
    p_local = np.array(p, dtype=np.float64)
    p_file = p_local @ rz(yaw).T + np.array(origin)
    x, y, z = to_scanner_frame(p_file[:, 0], p_file[:, 1], p_file[:, 2], origin, yaw)
    scale = 1.0 + np.abs(p_file).max()
    np.testing.assert_allclose(np.stack([x, y, z], 1), p_local, atol=1e-11 * scale)
    r, az, pol = cartesian_to_spherical(x, y, z)
    assert np.all(az >= -PI32) and np.all(az < PI32)
    ok = r > 0
    assert np.all((pol[ok] >= 0) & (pol[ok] <= PI32))
    back = np.stack(spherical_to_cartesian(r, az, pol), 1)
    # float32 range/angles: relative error ~1e-7 of the range
    tol = 4e-7 * r.astype(np.float64)[:, None] + 1e-30
    assert np.all(np.abs(back[ok] - np.stack([x, y, z], 1)[ok]) <= tol[ok] * 3)


# ----------------------------------------------------------------------------- Parquet output


def test_parquet_schema_dtypes_metadata_row_order(tmp_path, monkeypatch):
    # check row-group splitting cheaply
    monkeypatch.setattr(spherical_store, "ROW_GROUP_SIZE", 1000)
    xyz = sphere_points(2500, seed=5, r_min=0.0, r_max=5.0)
    xyz[:10] = [0.01, 0.0, 0.0]  # closer than min_range
    rgb8 = np.random.default_rng(1).integers(0, 256, (2500, 3))
    src = write_las(tmp_path / "s.laz", xyz, rgb=rgb8 * 256, intensity=np.arange(2500), gt=True)
    out = tmp_path / "out" / "s.parquet"
    summary = write_spherical(src, out, scan_name="plotA", chunk_size=700)
    pf = pq.ParquetFile(out)
    assert [pf.metadata.row_group(i).num_rows for i in range(pf.num_row_groups)] == [1000] * 2 + [
        500
    ]
    t = pf.read()
    assert t.column_names == BASE_COLUMNS + ["intensity", "valid", "gt_label", "tree_id"]
    types = {f.name: str(f.type) for f in t.schema}
    assert types == {
        "point_id": "uint64", "x": "double", "y": "double", "z": "double", "range": "float",
        "azimuth": "float", "polar": "float", "red": "uint8", "green": "uint8", "blue": "uint8",
        "intensity": "float", "valid": "bool", "gt_label": "uint8", "tree_id": "int32",
    }  # fmt: skip
    d = t.to_pydict()
    np.testing.assert_array_equal(d["point_id"], np.arange(2500))
    np.testing.assert_allclose(np.stack([d["x"], d["y"], d["z"]], 1), xyz, atol=6e-4)
    np.testing.assert_array_equal(d["red"], rgb8[:, 0])
    np.testing.assert_array_equal(d["tree_id"], np.arange(2500) % 7)
    valid = np.array(d["valid"])
    assert (
        not valid[:10].any() and valid[10:].sum() == (np.linalg.norm(xyz[10:], axis=1) >= 0.1).sum()
    )
    md = {k.decode(): v.decode() for k, v in pf.schema_arrow.metadata.items()}
    assert md["cubeseg.scan"] == "plotA"
    assert md["cubeseg.source"] == str(src)
    assert md["cubeseg.source_sha256"] == sha256_file(src)
    assert json.loads(md["cubeseg.origin"]) == [0, 0, 0]
    assert float(md["cubeseg.yaw_deg"]) == 0.0
    assert json.loads(md["cubeseg.pose"]) is None
    assert md["cubeseg.color"] == "rgb"
    assert int(md["cubeseg.n_points"]) == 2500
    assert int(md["cubeseg.n_valid"]) == valid.sum() == summary["n_valid"]
    assert md["cubeseg.version"] == cubeseg.__version__
    assert summary["n_points"] == 2500 and summary["n_invalid"] == 2500 - valid.sum()
    assert summary["row_groups"] == 3


def test_default_row_groups_of_one_million(tmp_path):
    rgb = np.arange(3_600_000).reshape(-1, 3) % 256  # colour that varies (one colour is refused)
    src = write_las(tmp_path / "m.las", sphere_points(1_200_000, seed=2), rgb=rgb)
    out = tmp_path / "m.parquet"
    write_spherical(src, out, scan_name="m", chunk_size=300_000)
    md = pq.read_metadata(out)
    assert [md.row_group(i).num_rows for i in range(md.num_row_groups)] == [1_000_000, 200_000]


def test_registered_las_origin_and_yaw(tmp_path):
    p_local = sphere_points(3000, seed=7, r_min=1, r_max=20)
    origin, yaw = np.array([512_345.25, 5_400_123.5, 310.0]), 123.0
    p_file = p_local @ rz(yaw).T + origin
    src = write_las(
        tmp_path / "reg.laz", p_file, rgb=np.full((3000, 3), 300) + np.arange(3000)[:, None]
    )
    out = tmp_path / "reg.parquet"
    write_spherical(src, out, SphericalSettings(origin=tuple(origin), yaw_deg=yaw), scan_name="reg")
    t = pq.read_table(out).to_pydict()
    got = np.stack([t["x"], t["y"], t["z"]], 1)
    np.testing.assert_allclose(got, p_local, atol=1e-3)  # LAS scale 1 mm
    r, az, pol = cartesian_to_spherical(p_local[:, 0], p_local[:, 1], p_local[:, 2])
    np.testing.assert_allclose(t["range"], r, atol=1e-3)
    assert np.max(np.abs(np.array(t["polar"]) - pol) * r) < 2e-3
    daz = np.angle(np.exp(1j * (np.array(t["azimuth"]) - az)))
    rho = np.hypot(p_local[:, 0], p_local[:, 1])
    assert np.max(np.abs(daz) * rho) < 2e-3  # 1 mm quantisation seen from the scanner
    md = pq.read_schema(out).metadata
    assert json.loads(md[b"cubeseg.origin"]) == list(origin)
    assert float(md[b"cubeseg.yaw_deg"]) == yaw


def test_e57_pose_is_undone(tmp_path):
    q = np.array([math.cos(0.6), 0.0, 0.0, math.sin(0.6)])
    p = sphere_points(400, seed=9, r_min=1, r_max=10)
    data = {"cartesianX": p[:, 0], "cartesianY": p[:, 1], "cartesianZ": p[:, 2]}
    for c in ("colorRed", "colorGreen", "colorBlue"):
        data[c] = (np.arange(400) % 200).astype(np.uint8)
    src = write_e57(
        tmp_path / "posed.e57",
        [{"data": data, "rotation": q, "translation": np.array([5.0, 6.0, 7.0])}],
    )
    out = tmp_path / "posed.parquet"
    write_spherical(src, out, SphericalSettings(origin=(1, 0, 0), yaw_deg=90), scan_name="posed")
    d = pq.read_table(out).to_pydict()
    # pose undone first (stored scanner coordinates), then the config origin/yaw on top
    expect = np.stack(to_scanner_frame(p[:, 0], p[:, 1], p[:, 2], (1, 0, 0), 90), 1)
    np.testing.assert_allclose(np.stack([d["x"], d["y"], d["z"]], 1), expect, atol=1e-5)
    assert d["red"] == (np.arange(400) % 200).tolist()
    pose = json.loads(pq.read_schema(out).metadata[b"cubeseg.pose"])
    np.testing.assert_allclose(pose["rotation"], q, atol=1e-12)
    assert pose["translation"] == [5, 6, 7]


def test_e57_and_ptx_outputs(tmp_path):
    out = tmp_path / "pump.parquet"
    summary = write_spherical(PUMP_E57, out, scan_name="pump")
    assert summary["n_points"] == 155_201 == summary["n_valid"]
    t = pq.read_table(out)
    assert t.column_names == BASE_COLUMNS + ["intensity", "valid", "row_index", "column_index"]
    assert str(t.schema.field("row_index").type) == "int32"
    r = t.column("range").to_numpy()
    assert 1.98 < r.min() and r.max() < 5.43
    assert json.loads(t.schema.metadata[b"cubeseg.pose"]) is None

    # PTX scan 0: pose undone -> the stored scanner coordinates; zero points kept, invalid
    s0 = ptx_scan0()
    out = tmp_path / "ptx0.parquet"
    summary = write_spherical(PTX_FIXTURE, out, SphericalSettings(scan_index=0), scan_name="ptx_0")
    assert summary["n_points"] == 12 and summary["n_invalid"] == 2
    d = pq.read_table(out).to_pydict()
    np.testing.assert_allclose(np.stack([d["x"], d["y"], d["z"]], 1), s0["local"], atol=1e-9)
    np.testing.assert_array_equal(d["valid"], s0["valid"])
    np.testing.assert_array_equal(d["point_id"], np.arange(12))
    np.testing.assert_array_equal(d["column_index"], np.arange(12) // 3)
    pose = json.loads(pq.read_schema(out).metadata[b"cubeseg.pose"])
    np.testing.assert_allclose(pose["translation"], [10, -5, 1.5])
    np.testing.assert_allclose(
        pose["rotation"], [math.cos(math.pi / 12), 0, 0, math.sin(math.pi / 12)], atol=1e-5
    )


def test_intensity_mode(tmp_path):
    xyz = sphere_points(4000, seed=3, r_min=1)
    intensity = np.random.default_rng(0).integers(100, 5000, 4000)
    src = write_las(tmp_path / "i.laz", xyz, intensity=intensity)
    out = tmp_path / "i.parquet"
    with pytest.raises(MissingColorError, match=r"i\.laz.*color: intensity"):
        write_spherical(src, out, scan_name="i")
    _nothing_left(out)
    write_spherical(src, out, SphericalSettings(color="intensity"), scan_name="i")
    t = pq.read_table(out).to_pydict()
    assert t["red"] == t["green"] == t["blue"]
    assert np.corrcoef(t["red"], t["intensity"])[0, 1] > 0.99
    assert pq.read_schema(out).metadata[b"cubeseg.color"] == b"intensity"


def test_late_16bit_colour_restarts_and_is_consistent(tmp_path):
    rgb = np.full((3000, 3), 100)
    rgb[2500:] = 40_000
    src = write_las(tmp_path / "late.laz", sphere_points(3000), rgb=rgb)
    out = tmp_path / "late.parquet"
    write_spherical(src, out, scan_name="late", chunk_size=500)
    red = pq.read_table(out).column("red").to_numpy()
    np.testing.assert_array_equal(red[:2500], 100 >> 8)
    np.testing.assert_array_equal(red[2500:], 40_000 >> 8)
    assert pq.read_metadata(out).num_rows == 3000


# ----------------------------------------------------------------------------- bad inputs


def test_bad_inputs_leave_nothing(tmp_path):
    out = tmp_path / "res" / "x.parquet"
    unknown = tmp_path / "scan.pcd"
    unknown.write_text("x")
    with pytest.raises(ScanReadError, match=r"scan\.pcd.*supported extensions are \.e57"):
        write_spherical(unknown, out, scan_name="x")
    junk = tmp_path / "junk.laz"
    junk.write_bytes(b"\x00junk" * 100)
    with pytest.raises(ScanReadError, match=r"junk\.laz"):
        write_spherical(junk, out, scan_name="x")
    full = write_las(tmp_path / "full.laz", sphere_points(30_000), rgb=np.ones((30_000, 3)))
    cut = tmp_path / "cut.laz"
    cut.write_bytes(full.read_bytes()[: int(full.stat().st_size * 0.6)])
    with pytest.raises(ScanReadError, match=r"cut\.laz"):
        write_spherical(cut, out, scan_name="x")
    _nothing_left(out)
    e57 = tmp_path / "cut.e57"
    e57.write_bytes(PUMP_E57.read_bytes()[:2_000_000])
    with pytest.raises(ScanReadError, match=r"cut\.e57"):
        write_spherical(e57, out, scan_name="x")
    empty = write_las(tmp_path / "empty.laz", np.zeros((0, 3)), rgb=np.zeros((0, 3)))
    with pytest.raises(EmptyScanError, match=r"empty\.laz.*no points"):
        write_spherical(empty, out, scan_name="x")
    near = write_las(tmp_path / "near.laz", np.full((50, 3), 0.01), rgb=np.ones((50, 3)))
    with pytest.raises(
        EmptyScanError, match=r"near\.laz.*none of its 50 points is valid.*min_range"
    ):
        write_spherical(near, out, scan_name="x", chunk_size=20)
    s = ptx_scan0()
    s["local"][:] = 0.0
    zeros = write_ptx(tmp_path / "zeros.ptx", [s])
    with pytest.raises(EmptyScanError, match=r"zeros\.ptx.*none of its 12 points is valid"):
        write_spherical(zeros, out, scan_name="x")
    with pytest.raises(ScanReadError, match=r"scan_index 3 is out of range"):
        write_spherical(PTX_FIXTURE, out, SphericalSettings(scan_index=3), scan_name="x")
    with pytest.raises(ConfigError, match=r"color must be one of rgb, intensity"):
        write_spherical(PUMP_E57, out, SphericalSettings(color="grey"), scan_name="x")
    with pytest.raises(ConfigError, match=r"origin must be 3"):
        write_spherical(PUMP_E57, out, SphericalSettings(origin=(1, 2)), scan_name="x")
    with pytest.raises(ConfigError, match=r"min_range must be >= 0"):
        write_spherical(PUMP_E57, out, SphericalSettings(min_range=-1), scan_name="x")
    _nothing_left(out)


def test_failure_keeps_previous_output_untouched(tmp_path):
    out = tmp_path / "keep.parquet"
    out.write_bytes(b"old")
    with pytest.raises(ScanReadError):
        write_spherical(tmp_path / "missing.laz", out, scan_name="x")
    assert out.read_bytes() == b"old"


def test_failure_in_writer_thread_propagates_and_leaves_nothing(tmp_path, monkeypatch):
    src = write_las(tmp_path / "w.laz", sphere_points(5000), rgb=np.ones((5000, 3)))

    def boom(*args, **kwargs):
        raise RuntimeError("disk full (simulated)")

    monkeypatch.setattr(spherical, "cartesian_to_spherical", boom)
    out = tmp_path / "w.parquet"
    with pytest.raises(RuntimeError, match="disk full"):
        write_spherical(src, out, scan_name="w", chunk_size=500)
    _nothing_left(out)
