"""cubeseg.io.source and its readers (las, e57, ptx) on real LAS/LAZ, E57 (incl. a real scan) and PTX."""

from __future__ import annotations

import numpy as np
import pye57
import pytest
from spherical_fixtures import (
    PTX_FIXTURE,
    PUMP_E57,
    ptx_scan0,
    ptx_scan1,
    rz,
    sphere_points,
    write_e57,
    write_e57_spherical,
    write_las,
    write_ptx,
)

from cubeseg.errors import ConfigError, EmptyScanError, MissingColorError, ScanReadError
from cubeseg.io.pose import matrix_to_quaternion, quaternion_to_matrix
from cubeseg.io.source import count_scans, open_scan


def _collect(source, **kw) -> dict[str, np.ndarray]:
    parts = list(source.chunks(**kw))
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


# ----------------------------------------------------------------------------- LAS / LAZ


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_true_16bit_colour_and_fields(tmp_path, suffix):
    xyz = sphere_points(2500, seed=1)
    rgb8 = np.random.default_rng(2).integers(0, 256, size=(2500, 3))
    path = write_las(
        tmp_path / f"a{suffix}", xyz, rgb=rgb8 * 257, intensity=np.arange(2500), gt=True
    )
    src = open_scan(path, chunk_size=1000)
    assert src.format == "las" and src.n_points == 2500 and src.pose is None
    assert src.has_color and src.has_ground_truth
    assert src.fields == (
        "x", "y", "z", "red", "green", "blue", "intensity", "valid", "gt_label", "tree_id",
    )  # fmt: skip
    chunks = list(src.chunks())
    assert [len(c["x"]) for c in chunks] == [1000, 1000, 500]
    d = _collect(src)
    np.testing.assert_allclose(np.stack([d["x"], d["y"], d["z"]], 1), xyz, atol=0.0006)
    for i, c in enumerate(("red", "green", "blue")):
        assert d[c].dtype == np.uint8
        np.testing.assert_array_equal(d[c], rgb8[:, i])
    assert d["x"].dtype == np.float64 and d["intensity"].dtype == np.float32
    np.testing.assert_array_equal(d["intensity"], np.arange(2500))
    assert d["valid"].dtype == bool and d["valid"].all()
    assert d["gt_label"].dtype == np.uint8 and d["tree_id"].dtype == np.int32
    np.testing.assert_array_equal(d["gt_label"], np.arange(2500) % 3 == 0)
    np.testing.assert_array_equal(d["tree_id"], np.arange(2500) % 7)


def test_las_8bit_values_in_16bit_field_taken_as_they_are(tmp_path):
    rgb8 = np.random.default_rng(3).integers(0, 256, size=(700, 3))
    rgb8[0] = 255
    path = write_las(tmp_path / "b.laz", sphere_points(700), rgb=rgb8)
    d = _collect(open_scan(path, chunk_size=300))
    np.testing.assert_array_equal(np.stack([d["red"], d["green"], d["blue"]], 1), rgb8)


def test_las_16bit_colour_revealed_late_is_still_shifted(tmp_path):
    # the first chunks hold only values <= 255, a later one holds 16-bit values
    rgb = np.full((900, 3), 200)
    rgb[850:] = 50_000
    path = write_las(tmp_path / "c.las", sphere_points(900), rgb=rgb)
    d = _collect(open_scan(path, chunk_size=100))
    np.testing.assert_array_equal(d["red"][:850], 0)
    np.testing.assert_array_equal(d["red"][850:], 50_000 >> 8)


def test_las_without_colour_needs_intensity_mode(tmp_path):
    xyz = sphere_points(1000)
    intensity = np.linspace(0, 60_000, 1000).astype(np.uint16)
    path = write_las(tmp_path / "noc.laz", xyz, intensity=intensity)
    with pytest.raises(MissingColorError, match=r"noc\.laz.*no colour.*color: intensity"):
        open_scan(path)
    src = open_scan(path, color="intensity")
    assert not src.has_color
    d = _collect(src)
    assert np.array_equal(d["red"], d["green"]) and np.array_equal(d["red"], d["blue"])
    lo, hi = np.percentile(intensity, [0.5, 99.5])
    expect = np.clip(np.rint((intensity.astype(np.float64) - lo) * 255 / (hi - lo)), 0, 255)
    assert np.abs(d["red"].astype(int) - expect).max() <= 1
    assert d["red"].min() == 0 and d["red"].max() == 255


def test_count_scans_las(tmp_path):
    assert count_scans(write_las(tmp_path / "one.las", sphere_points(10))) == 1


# ----------------------------------------------------------------------------- E57


def test_real_e57_pump_scan():
    assert count_scans(PUMP_E57) == 1
    src = open_scan(PUMP_E57, chunk_size=40_000)
    assert src.format == "e57" and src.n_points == 155_201 and src.pose is None
    assert src.has_color and not src.has_ground_truth
    assert {"row_index", "column_index", "intensity"} <= set(src.fields)
    d = _collect(src)
    with pye57.E57(str(PUMP_E57)) as e:
        raw = e.read_scan_raw(0)
    assert len(d["x"]) == 155_201 and d["valid"].all()
    np.testing.assert_array_equal(d["x"], raw["cartesianX"])
    np.testing.assert_array_equal(d["z"], raw["cartesianZ"])
    np.testing.assert_array_equal(d["red"], raw["colorRed"])  # limits 0..255: unchanged
    np.testing.assert_array_equal(d["blue"], raw["colorBlue"])
    np.testing.assert_array_equal(d["row_index"], raw["rowIndex"])
    np.testing.assert_array_equal(d["column_index"], raw["columnIndex"])
    assert d["row_index"].dtype == np.int32 and d["row_index"].max() == 1073
    assert d["column_index"].max() == 344
    r = np.sqrt(d["x"] ** 2 + d["y"] ** 2 + d["z"] ** 2)
    assert 1.98 < r.min() and r.max() < 5.43


def _e57_scan(n, seed, *, invalid=None, colour=True):
    xyz = sphere_points(n, seed=seed, r_min=1, r_max=10)
    data = {"cartesianX": xyz[:, 0], "cartesianY": xyz[:, 1], "cartesianZ": xyz[:, 2]}
    data["intensity"] = np.linspace(0.0, 1.0, n).astype(np.float32)
    if colour:
        rng = np.random.default_rng(seed)
        for c in ("colorRed", "colorGreen", "colorBlue"):
            data[c] = rng.integers(0, 256, n).astype(np.uint8)
    if invalid is not None:
        data["cartesianInvalidState"] = invalid.astype(np.int8)
    return data


def test_e57_pose_invalid_states_and_multiple_scans(tmp_path):
    q = np.array([np.cos(0.35), 0.0, 0.0, np.sin(0.35)])  # 40.1 deg about z
    t = np.array([100.0, -20.0, 3.0])
    state = np.zeros(500, dtype=np.int8)
    state[[3, 10, 11]] = [1, 2, 2]
    s0 = _e57_scan(500, 1, invalid=state)
    s1 = _e57_scan(300, 2, colour=False)
    path = write_e57(
        tmp_path / "multi.e57",
        [{"data": s0, "rotation": q, "translation": t}, {"data": s1}],
    )
    assert count_scans(path) == 2
    src = open_scan(path, scan_index=0, chunk_size=128)
    assert src.pose is not None
    np.testing.assert_allclose(src.pose["rotation"], q, atol=1e-12)
    np.testing.assert_allclose(src.pose["translation"], t)
    local = _collect(src, frame="scanner")
    world = _collect(src)  # file coordinates: R p + t
    p = np.stack([s0["cartesianX"], s0["cartesianY"], s0["cartesianZ"]], 1)
    p_local = np.stack([local["x"], local["y"], local["z"]], 1)
    np.testing.assert_allclose(p_local, p, atol=1e-5)  # stored as float32 by pye57
    p_world = np.stack([world["x"], world["y"], world["z"]], 1)
    np.testing.assert_allclose(p_world, p_local @ quaternion_to_matrix(q).T + t, atol=1e-9)
    np.testing.assert_array_equal(world["valid"], state == 0)
    np.testing.assert_array_equal(world["red"], s0["colorRed"])
    # the second scan has no colour
    with pytest.raises(MissingColorError, match=r"multi\.e57.*scan 1.*color: intensity"):
        open_scan(path, scan_index=1)
    grey = _collect(open_scan(path, scan_index=1, color="intensity"))
    assert grey["red"][0] == 0 and grey["red"][-1] == 255
    assert np.all(np.diff(grey["red"].astype(int)) >= 0)
    with pytest.raises(ScanReadError, match=r"multi\.e57.*2 scans.*scan_index"):
        open_scan(path)
    with pytest.raises(ScanReadError, match=r"scan_index 2 is out of range.*0\.\.1"):
        open_scan(path, scan_index=2)


def test_quaternion_matrix_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        q *= np.sign(q[0])
        m = quaternion_to_matrix(q)
        np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(matrix_to_quaternion(m), q, atol=1e-9)


# ----------------------------------------------------------------------------- PTX


def test_ptx_fixture_two_scans_zero_points_and_transform():
    assert count_scans(PTX_FIXTURE) == 2
    s0 = ptx_scan0()
    src = open_scan(PTX_FIXTURE, scan_index=0, chunk_size=5)
    assert src.format == "ptx" and src.n_points == 12 and src.has_color
    assert {"row_index", "column_index", "intensity", "valid"} <= set(src.fields)
    np.testing.assert_allclose(quaternion_to_matrix(src.pose["rotation"]), rz(30), atol=1e-5)
    np.testing.assert_allclose(src.pose["translation"], [10, -5, 1.5])
    local = _collect(src, frame="scanner")
    p = np.stack([local["x"], local["y"], local["z"]], 1)
    np.testing.assert_allclose(p, s0["local"], atol=1e-9)
    np.testing.assert_array_equal(local["valid"], s0["valid"])
    assert (~local["valid"]).sum() == 2
    np.testing.assert_array_equal(local["red"], s0["rgb"][:, 0])
    np.testing.assert_allclose(local["intensity"], s0["intensity"], atol=1e-6)
    np.testing.assert_array_equal(local["column_index"], np.arange(12) // 3)
    np.testing.assert_array_equal(local["row_index"], np.arange(12) % 3)
    world = _collect(src)
    pw = np.stack([world["x"], world["y"], world["z"]], 1)
    np.testing.assert_allclose(pw, s0["local"] @ rz(30).T + [10, -5, 1.5], atol=1e-5)

    s1 = ptx_scan1()
    with pytest.raises(MissingColorError, match=r"two_scans\.ptx.*scan 1.*color: intensity"):
        open_scan(PTX_FIXTURE, scan_index=1)
    src1 = open_scan(PTX_FIXTURE, scan_index=1, color="intensity")
    assert src1.pose is None and src1.n_points == 4
    d1 = _collect(src1)
    np.testing.assert_allclose(np.stack([d1["x"], d1["y"], d1["z"]], 1), s1["local"])
    assert d1["red"][0] == 0 and d1["red"][-1] == 255


def test_ptx_large_scan_streams_in_chunks(tmp_path):
    s = ptx_scan1()
    n_cols, n_rows = 50, 40
    xyz = sphere_points(n_cols * n_rows, seed=4)
    s.update(
        cols=n_cols,
        rows=n_rows,
        local=np.round(xyz, 6),
        intensity=np.linspace(0, 1, n_cols * n_rows),
        rgb=np.random.default_rng(0).integers(0, 256, (n_cols * n_rows, 3)),
    )
    path = write_ptx(tmp_path / "big.ptx", [s])
    src = open_scan(path, chunk_size=300)
    parts = list(src.chunks())
    assert len(parts) > 3
    d = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    np.testing.assert_allclose(np.stack([d["x"], d["y"], d["z"]], 1), s["local"])
    np.testing.assert_array_equal(d["green"], s["rgb"][:, 1])


# ----------------------------------------------------------------------------- bad inputs


def test_unknown_extension_lists_supported(tmp_path):
    p = tmp_path / "scan.xyz"
    p.write_text("1 2 3\n")
    with pytest.raises(ScanReadError, match=r"scan\.xyz.*\.e57, \.las, \.laz, \.ptx"):
        open_scan(p)
    with pytest.raises(ScanReadError, match="supported extensions"):
        count_scans(p)


def test_missing_file(tmp_path):
    with pytest.raises(ScanReadError, match=r"nope\.laz.*not found"):
        open_scan(tmp_path / "nope.laz")


@pytest.mark.parametrize("suffix", [".las", ".laz", ".e57", ".ptx"])
def test_corrupt_files(tmp_path, suffix):
    p = tmp_path / f"junk{suffix}"
    p.write_bytes(b"this is not a scan\x00\x01\x02" * 50)
    with pytest.raises(ScanReadError, match=rf"junk\{suffix}"):
        src = open_scan(p)
        list(src.chunks())


def test_truncated_laz_and_las(tmp_path):
    for suffix in (".laz", ".las"):
        full = write_las(
            tmp_path / f"full{suffix}", sphere_points(20_000), rgb=np.ones((20_000, 3))
        )
        cut = tmp_path / f"cut{suffix}"
        cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
        with pytest.raises(ScanReadError, match=rf"cut\{suffix}"):
            src = open_scan(cut)
            list(src.chunks())


def test_truncated_e57(tmp_path):
    cut = tmp_path / "cut.e57"
    cut.write_bytes(PUMP_E57.read_bytes()[:1_000_000])
    with pytest.raises(ScanReadError, match=r"cut\.e57"):
        list(open_scan(cut).chunks())


def test_truncated_and_corrupt_ptx(tmp_path):
    lines = PTX_FIXTURE.read_text().splitlines()
    cut = tmp_path / "cut.ptx"
    cut.write_text("\n".join(lines[:16]) + "\n")  # header + 6 of 12 points
    with pytest.raises(ScanReadError, match=r"cut\.ptx.*truncated.*12 point lines"):
        open_scan(cut)
    for name, row, line, match in [
        ("bad", 13, "1.0 2.0 oops 0.5 1 2 3", r"bad\.ptx"),
        ("ragged", 14, "1.0 2.0 3.0 0.5", r"ragged\.ptx.*7 numbers"),
    ]:
        path = tmp_path / f"{name}.ptx"
        bad_lines = list(lines)
        bad_lines[row] = line
        path.write_text("\n".join(bad_lines) + "\n")
        with pytest.raises(ScanReadError, match=match):
            list(open_scan(path, scan_index=0).chunks())


def test_empty_scans(tmp_path):
    las = write_las(tmp_path / "empty.laz", np.zeros((0, 3)), rgb=np.zeros((0, 3)))
    with pytest.raises(EmptyScanError, match=r"empty\.laz.*no points"):
        open_scan(las)
    s = ptx_scan1()
    s.update(cols=0, rows=0, local=np.zeros((0, 3)), intensity=np.zeros(0))
    ptx = write_ptx(tmp_path / "empty.ptx", [s])
    with pytest.raises(EmptyScanError, match=r"empty\.ptx.*no points"):
        open_scan(ptx, color="intensity")


def test_scan_index_out_of_range(tmp_path):
    las = write_las(tmp_path / "one.laz", sphere_points(10), rgb=np.ones((10, 3)))
    with pytest.raises(ScanReadError, match=r"one\.laz.*scan_index 1 is out of range"):
        open_scan(las, scan_index=1)
    with pytest.raises(ScanReadError, match=r"pumpAVisualReferenceImage.*scan_index 1.*0\.\.0"):
        open_scan(PUMP_E57, scan_index=1)
    with pytest.raises(ScanReadError, match=r"two_scans\.ptx.*scan_index 5.*0\.\.1"):
        open_scan(PTX_FIXTURE, scan_index=5)
    with pytest.raises(ScanReadError, match=r"2 scans"):
        open_scan(PTX_FIXTURE)


def test_bad_options(tmp_path):
    with pytest.raises(ConfigError, match=r"color must be one of rgb, intensity; got 'grey'"):
        open_scan(PUMP_E57, color="grey")
    with pytest.raises(ConfigError, match="chunk_size"):
        open_scan(PUMP_E57, chunk_size=0)
    with pytest.raises(ConfigError, match="frame"):
        next(open_scan(PUMP_E57).chunks(frame="world"))


def test_e57_spherical_coordinates_16bit_colour_and_invalid_state(tmp_path):
    n = 300
    rng = np.random.default_rng(5)
    rae = np.stack(
        [rng.uniform(1, 20, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(-1, 1, n)], axis=1
    )
    rgb16 = rng.integers(0, 65536, (n, 3))
    state = np.zeros(n, dtype=np.int8)
    state[:5] = 1
    path = write_e57_spherical(tmp_path / "sph.e57", rae, rgb16, state)
    src = open_scan(path, chunk_size=64)
    assert src.fields[:3] == ("x", "y", "z") and "intensity" not in src.fields
    d = _collect(src)
    r, az, el = rae.T
    expect = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)
    np.testing.assert_allclose(np.stack([d["x"], d["y"], d["z"]], 1), expect, atol=1e-9)
    np.testing.assert_array_equal(d["valid"], state == 0)
    # colour scaled from the header limits 0..65535 to 0..255
    np.testing.assert_array_equal(d["red"], np.rint(rgb16[:, 0] * 255 / 65535).astype(np.uint8))
    np.testing.assert_array_equal(d["blue"], np.rint(rgb16[:, 2] * 255 / 65535).astype(np.uint8))


def test_ptx_position_lines_disagreeing_with_matrix_warn(tmp_path, caplog):
    lines = PTX_FIXTURE.read_text().splitlines()
    lines[2] = "0 0 0"  # scanner position differs from the matrix translation (a UCS)
    path = tmp_path / "ucs.ptx"
    path.write_text("\n".join(lines) + "\n")
    with caplog.at_level("WARNING", logger="cubeseg.io.ptx"):
        src = open_scan(path, scan_index=0)
    assert "4x4 transform is used" in caplog.text
    np.testing.assert_allclose(src.pose["translation"], [10, -5, 1.5])
