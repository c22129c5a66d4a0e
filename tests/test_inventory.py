"""Tests of the tree inventory: the circle and cylinder fits, one stem's row, a whole small
synthetic scan against its trees.csv, the scoring, and the GeoPackage read back by GDAL."""

from __future__ import annotations

import json
import math
import shutil
import subprocess

import laspy
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from laspy.vlrs.known import WktCoordinateSystemVlr

from cubeseg.errors import ConfigError, FormatError
from cubeseg.evaluation.clustering import cluster_points
from cubeseg.inventory.fitting import VISIBLE_DEG, arc_coverage_deg, fit_circle, fit_cylinder
from cubeseg.inventory.gpkg import crs_from_las_header, write_points_gpkg
from cubeseg.inventory.inventory import scanner_position, write_inventory
from cubeseg.inventory.inventory_metrics import (
    METRICS_COLUMNS,
    score_inventory,
    write_inventory_metrics,
)
from cubeseg.inventory.stem import INVENTORY_DEFAULTS, measure_stem, surface_centre
from cubeseg.inventory.table import INVENTORY_COLUMNS, read_inventory
from cubeseg.io.lasout import write_labeled_las
from cubeseg.io.stores import read_ground
from cubeseg.pointcloud.ground import write_ground
from cubeseg.projection.spherical import SphericalSettings, write_spherical
from cubeseg.synthetic import write_synthetic_scan

UTM54N_WKT = (
    'PROJCS["WGS 84 / UTM zone 54N",GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",'
    '6378137,298.257223563,AUTHORITY["EPSG","7030"]],AUTHORITY["EPSG","6326"]],PRIMEM['
    '"Greenwich",0,AUTHORITY["EPSG","8901"]],UNIT["degree",0.0174532925199433,AUTHORITY['
    '"EPSG","9122"]],AUTHORITY["EPSG","4326"]],PROJECTION["Transverse_Mercator"],PARAMETER['
    '"latitude_of_origin",0],PARAMETER["central_meridian",141],PARAMETER["scale_factor",'
    '0.9996],PARAMETER["false_easting",500000],PARAMETER["false_northing",0],UNIT["metre",1,'
    'AUTHORITY["EPSG","9001"]],AXIS["Easting",EAST],AXIS["Northing",NORTH],AUTHORITY["EPSG",'
    '"32654"]]'
)
#: Map coordinates of the registered copy's scanner (UTM 54N, metres).
MAP_ORIGIN = np.array([512345.0, 3987654.0, 120.0])


def visible_arc(
    rng: np.random.Generator,
    *,
    centre: tuple[float, float],
    r: float,
    arc_deg: float,
    n: int,
    noise: float = 0.005,
) -> np.ndarray:
    """Points on the near side of a circle as a scanner at the origin sees it.

    The points face the scanner (the arc is centred on the direction to it), their range
    gets Gaussian noise along the line of sight, as a single station's returns do.
    """
    c = np.asarray(centre, dtype=np.float64)
    towards = math.atan2(-c[1], -c[0])
    t = towards + np.radians(rng.uniform(-arc_deg / 2, arc_deg / 2, n))
    p = c + r * np.column_stack([np.cos(t), np.sin(t)])
    dist = np.hypot(p[:, 0], p[:, 1])
    return p * ((dist + rng.normal(0, noise, n)) / dist)[:, None]


# --------------------------------------------------------------------------- fits


def test_arc_coverage_counts_the_largest_gap():
    t = np.radians(np.linspace(0, 90, 50))
    xy = np.column_stack([np.cos(t), np.sin(t)])
    assert arc_coverage_deg(xy, (0, 0)) == pytest.approx(90.0)
    # a gap across the +-180 deg wrap is still one gap
    t = np.radians(np.r_[np.linspace(150, 180, 20), np.linspace(-180, -150, 20)])
    assert arc_coverage_deg(np.column_stack([np.cos(t), np.sin(t)]), (0, 0)) == pytest.approx(
        60.0, abs=1e-6
    )
    assert arc_coverage_deg(np.zeros((1, 2)), (0, 0)) == 0.0


@pytest.mark.parametrize("arc_deg", [100, 140, 180])
@pytest.mark.parametrize("r", [0.06, 0.15, 0.3])
def test_fit_circle_recovers_partial_arcs_with_noise_and_outliers(arc_deg, r):
    """A single station's half circle or less, 5 mm range noise, a branch and foliage."""
    rng = np.random.default_rng(int(arc_deg * 1000 + r * 100))
    centre = (6.0, -3.0)
    stem = visible_arc(rng, centre=centre, r=r, arc_deg=arc_deg, n=150)
    # a branch leaving the stem towards the scanner and foliage in front of it: 25 %
    towards = -np.asarray(centre) / np.hypot(*centre)
    side = np.array([-towards[1], towards[0]])
    branch = np.asarray(centre) + np.outer(r + rng.uniform(0.05, 0.4, 30), towards)
    branch += np.outer(rng.normal(0, 0.02, 30), side)
    foliage = np.asarray(centre) + towards * (r + 0.3) + rng.normal(0, 0.15, (20, 2))
    xy = np.vstack([stem, branch, foliage])
    fit = fit_circle(xy, inlier_threshold=0.015, seed=1)
    assert fit is not None
    # within its own uncertainty (a short arc of a thin stem: a few mm), 3 mm at most else
    assert abs(fit.r - r) < max(0.003, 3 * fit.r_se), (fit.r, r, fit.r_se)
    assert fit.r_se < 0.004
    assert math.hypot(fit.cx - centre[0], fit.cy - centre[1]) < max(0.004, 4 * fit.r_se)
    assert fit.residual < 0.006
    assert fit.n_inliers >= 140  # the stem's points, few others
    assert fit.inliers[150:].sum() <= 10  # branch and foliage left out
    # the arc around the fitted centre (noise moves the end points of a thin stem's arc)
    assert arc_deg - 15 < fit.arc_deg <= arc_deg + 12


def test_fit_circle_is_unbiased_on_many_noisy_half_circles():
    """Range noise along the line of sight and a visible half: no bias beyond 1 mm."""
    rng = np.random.default_rng(3)
    err = []
    for _ in range(60):
        r = rng.uniform(0.05, 0.3)
        fit = fit_circle(visible_arc(rng, centre=(8.0, 2.0), r=r, arc_deg=150, n=80), seed=0)
        err.append(2 * (fit.r - r))
    assert abs(np.mean(err)) < 0.001
    assert np.sqrt(np.mean(np.square(err))) < 0.004


def test_fit_circle_takes_only_the_side_the_scanner_sees():
    """Points on the far side of the circle cannot be the stem's: a station sees < 180 deg."""
    rng = np.random.default_rng(9)
    centre, r = np.array([3.0, 0.0]), 0.08
    near = visible_arc(rng, centre=tuple(centre), r=r, arc_deg=150, n=120)
    # another object's points that happen to lie on the circle, behind the stem
    t = np.radians(rng.uniform(-40, 40, 60))  # around +x: away from the scanner
    far = centre + r * np.column_stack([np.cos(t), np.sin(t)]) + rng.normal(0, 0.003, (60, 2))
    xy = np.vstack([near, far])
    blind = fit_circle(xy, seed=2)
    assert blind.arc_deg > 250 and blind.inliers[120:].sum() > 50
    fit = fit_circle(xy, viewpoint=(0.0, 0.0), seed=2)
    assert abs(fit.r - r) < 0.003
    assert fit.arc_deg <= 2 * VISIBLE_DEG
    assert fit.inliers[120:].sum() == 0 and fit.inliers[:120].sum() >= 110


def test_fit_circle_gives_none_without_a_circle():
    assert fit_circle(np.zeros((2, 2))) is None
    line = np.column_stack([np.linspace(0, 1, 50), np.zeros(50)])
    fit = fit_circle(line, max_radius=2.0)
    assert fit is None or fit.arc_deg < 30


def test_fit_cylinder_recovers_a_leaning_tapered_stem():
    rng = np.random.default_rng(4)
    lean, taper, r0, c0 = np.array([0.05, -0.03]), -0.015, 0.2, np.array([7.0, 4.0])
    h = rng.uniform(-0.6, 0.6, 1500)
    towards = math.atan2(-c0[1], -c0[0])
    t = towards + np.radians(rng.uniform(-60, 60, h.size))
    rad = r0 + taper * h
    xy = c0 + np.outer(h, lean) + rad[:, None] * np.column_stack([np.cos(t), np.sin(t)])
    xy += rng.normal(0, 0.004, xy.shape)
    fit = fit_cylinder(np.column_stack([xy, h]), (7.05, 4.02, 0.18, 0.0, 0.0))
    assert fit is not None
    assert fit.r == pytest.approx(r0, abs=0.002)
    assert fit.taper == pytest.approx(taper, abs=0.005)
    np.testing.assert_allclose(fit.lean, lean, atol=0.005)
    assert math.hypot(fit.cx - c0[0], fit.cy - c0[1]) < 0.003
    assert 100 < fit.arc_deg <= 130  # noise at the silhouettes widens the seen arc
    assert 0 < fit.r_se < 0.002


def test_surface_centre_moves_a_half_circle_back_to_its_axis():
    rng = np.random.default_rng(5)
    c, r = np.array([0.0, 10.0]), 0.25
    # evenly across the stem's width as the scanner sees it
    across = rng.uniform(-r, r, 400)
    xy = np.column_stack([c[0] + across, c[1] - np.sqrt(r * r - across**2)])
    est = surface_centre(xy, (0.0, 0.0))
    assert np.hypot(*(est - c)) < 0.02
    assert np.hypot(*(xy.mean(axis=0) - c)) > 0.15


# --------------------------------------------------------------------------- one stem


def stem_points(
    rng: np.random.Generator,
    *,
    base=(5.0, 2.0, 0.3),
    dbh=0.3,
    height=4.0,
    lean=(0.03, 0.0),
    arc_deg=160,
    spacing=0.01,
) -> tuple[np.ndarray, np.ndarray]:
    """A stem's visible side from a scanner at the origin: (xyz, height above ground)."""
    h = np.arange(0.0, height, spacing)
    hh = np.repeat(h, int(max(arc_deg / 2, 20)))
    rad = dbh / 2 * (1 - 0.02 * (hh - 1.3))
    axis = np.asarray(base[:2]) + np.outer(hh, lean)
    towards = np.arctan2(-axis[:, 1], -axis[:, 0])
    t = towards + np.radians(rng.uniform(-arc_deg / 2, arc_deg / 2, hh.size))
    xy = axis + rad[:, None] * np.column_stack([np.cos(t), np.sin(t)])
    d = np.hypot(xy[:, 0], xy[:, 1])
    xy *= ((d + rng.normal(0, 0.004, d.size)) / d)[:, None]
    xyz = np.column_stack([xy, base[2] + hh])
    return xyz, hh


def test_measure_stem_gives_dbh_and_axis():
    rng = np.random.default_rng(6)
    xyz, h = stem_points(rng)
    row = measure_stem(xyz, h, scanner_xy=(0, 0), seed=1)
    assert row["dbh_m"] == pytest.approx(0.3, abs=0.005)
    assert row["dbh_method"] == "cylinder" and row["dbh_reason"] == ""
    assert math.hypot(row["x"] - (5.0 + 1.3 * 0.03), row["y"] - 2.0) < 0.005
    assert math.hypot(row["base_x"] - 5.0, row["base_y"] - 2.0) < 0.01
    assert row["base_z"] == pytest.approx(0.3, abs=0.01)
    assert row["z"] == pytest.approx(1.6, abs=0.01)
    assert 140 < row["arc_deg"] <= 170
    assert row["fit_points"] > 1000
    assert row["seen_height_m"] == pytest.approx(h.max(), abs=1e-9)
    assert row["distance_m"] == pytest.approx(math.hypot(row["x"], row["y"]))
    circle = measure_stem(xyz, h, scanner_xy=(0, 0), method="circle")
    assert circle["dbh_m"] == pytest.approx(0.3, abs=0.006)
    assert circle["dbh_method"] == "circle"


def test_measure_stem_leaves_out_a_pole_beside_the_stem():
    """A pole 0.35 m from a stem, in the same instance and denser at breast height, ends at
    4 m; the stem goes on to 10 m. The DBH and the position are the stem's, not the pole's."""
    rng = np.random.default_rng(9)
    stem, hs = stem_points(rng, base=(5.0, 2.0, 0.3), dbh=0.14, height=10.0, lean=(0, 0))
    side = np.array([-2.0, 5.0]) / math.hypot(2.0, 5.0)  # across the line of sight
    pole_xy = np.array([5.0, 2.0]) + 0.35 * side
    pole, hp = stem_points(
        rng, base=(*pole_xy, 0.3), dbh=0.2, height=4.0, lean=(0, 0), spacing=0.004
    )
    xyz, h = np.vstack([stem, pole]), np.r_[hs, hp]
    row = measure_stem(xyz, h, scanner_xy=(0, 0), seed=1)
    assert row["dbh_m"] == pytest.approx(0.14, abs=0.005), row
    assert math.hypot(row["x"] - 5.0, row["y"] - 2.0) < 0.01
    alone = measure_stem(pole, hp, scanner_xy=(0, 0), seed=1)
    assert alone["dbh_m"] == pytest.approx(0.2, abs=0.005)  # the pole alone is measured


def test_measure_stem_says_why_there_is_no_dbh():
    rng = np.random.default_rng(7)
    xyz, h = stem_points(rng, spacing=0.2, arc_deg=20)  # a few points only
    row = measure_stem(xyz[:12], h[:12], scanner_xy=(0, 0))
    assert math.isnan(row["dbh_m"])
    assert row["dbh_reason"].split(";")[0] == "too_few_points"
    assert row["dbh_method"] == ""
    assert all(math.isfinite(row[k]) for k in ("x", "y", "z", "base_x", "base_y", "base_z"))
    # a thin sliver of the circumference: a circle, but not a trustworthy one
    xyz, h = stem_points(rng, arc_deg=25, dbh=0.5)
    row = measure_stem(xyz, h, scanner_xy=(0, 0))
    assert math.isnan(row["dbh_m"])
    assert "small_arc" in row["dbh_reason"].split(";")
    # no heights above ground at all
    row = measure_stem(xyz, np.full(len(h), np.nan), scanner_xy=(0, 0))
    assert row["dbh_reason"] == "no_height" and math.isnan(row["dbh_m"])


def test_measure_stem_local_ground_from_the_ground_around_it():
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(10)
    xyz, h = stem_points(rng, base=(5.0, 2.0, 0.3))
    # the terrain model 10 cm too high at the stem (h too small), the ground around it right
    t = rng.uniform(0, 2 * np.pi, 400)
    d = rng.uniform(0.4, 1.4, 400)
    ground = np.column_stack([5 + d * np.cos(t), 2 + d * np.sin(t), 0.3 + 0.02 * d * np.cos(t)])
    ground[:, 2] += rng.normal(0, 0.005, 400)
    row = measure_stem(
        xyz, h - 0.1, scanner_xy=(0, 0), ground_xyz=ground, ground_tree=cKDTree(ground[:, :2])
    )
    assert row["base_z"] == pytest.approx(0.3, abs=0.01)
    assert row["z"] == pytest.approx(1.6, abs=0.01)
    # a patch of ground points cannot give a slope: a level plane, not a wild extrapolation
    patch = np.column_stack(
        [5.3 + rng.uniform(0, 0.1, 100), 1.7 + rng.uniform(0, 0.1, 100), rng.normal(0.3, 0.01, 100)]
    )
    upper = h >= 2.5  # seen from 2.5 m up only
    row = measure_stem(
        xyz[upper], h[upper], scanner_xy=(0, 0), ground_xyz=patch,
        ground_tree=cKDTree(patch[:, :2]),
    )  # fmt: skip
    assert row["base_z"] == pytest.approx(0.3, abs=0.01)
    assert row["dbh_reason"] == "too_few_points" and math.isnan(row["dbh_m"])


def test_measure_stem_checks_its_settings():
    xyz, h = stem_points(np.random.default_rng(8))
    with pytest.raises(ConfigError, match="unknown inventory setting"):
        measure_stem(xyz, h, slice_width=0.2)
    with pytest.raises(ConfigError, match="inventory.method"):
        measure_stem(xyz, h, method="ransac")
    with pytest.raises(ConfigError, match="dbh_range_m"):
        measure_stem(xyz, h, dbh_range_m=[1.0, 0.5])


# --------------------------------------------------------------------------- a small scan


@pytest.fixture(scope="module")
def small_scan(tmp_path_factory):
    """A small synthetic plot through spherical and ground, labelled with its true stems.

    The labelled LAZ takes the stems of the truth as its instances (``stem_instance`` =
    ``tree_id`` on stem points that are not ground), as a perfect segmentation would, so
    that what is tested is the inventory. A second copy is moved into map coordinates (UTM)
    with a WKT CRS, as a registered scan.
    """
    d = tmp_path_factory.mktemp("inventory")
    scan = d / "scan.laz"
    trees = d / "scan.trees.csv"
    write_synthetic_scan(
        scan, seed=5, trees_path=trees, angular_step_deg=0.2, plot_radius_m=12.0,
        max_range_m=16.0, camera_shots=0, vertical_fov_deg=[-40, 20],
    )  # fmt: skip
    out = {"trees": trees, "dir": d}
    # the registered copy: same points and fields, map coordinates, a CRS
    src = laspy.read(scan)
    hdr = laspy.LasHeader(point_format=src.header.point_format, version="1.4")
    hdr.scales = src.header.scales
    hdr.offsets = np.floor(MAP_ORIGIN)
    hdr.vlrs.append(WktCoordinateSystemVlr(UTM54N_WKT))
    hdr.global_encoding.wkt = True
    reg = laspy.LasData(hdr)
    reg.x = np.asarray(src.x) + MAP_ORIGIN[0]
    reg.y = np.asarray(src.y) + MAP_ORIGIN[1]
    reg.z = np.asarray(src.z) + MAP_ORIGIN[2]
    for dim in src.point_format.dimension_names:
        if dim not in ("X", "Y", "Z"):
            reg[dim] = src[dim]
    reg.write(str(d / "reg.laz"))
    for name, src, origin in (("scan", scan, (0, 0, 0)), ("reg", d / "reg.laz", MAP_ORIGIN)):
        sph, gnd, lab = d / f"{name}.parquet", d / f"{name}.ground.parquet", d / f"{name}.lab.laz"
        write_spherical(src, sph, SphericalSettings(origin=tuple(origin)), scan_name=name)
        write_ground(sph, gnd)
        n = pq.read_metadata(sph).num_rows
        ground, _ = read_ground(gnd, n)
        with laspy.open(src) as r:
            pts = r.read()
        stem = (np.asarray(pts["gt_label"]) == 1) & ~ground
        inst = np.where(stem, np.asarray(pts["tree_id"]), 0).astype(np.uint32)
        write_labeled_las(
            src, lab,
            {"stem_prob": np.where(stem, 0.9, 0.1).astype(np.float32),
             "stem_label": stem.astype(np.uint8), "n_views": np.ones(n, np.uint8),
             "stem_instance": inst},
        )  # fmt: skip
        csv, gpkg = d / f"{name}.csv", d / f"{name}.gpkg"
        summary = write_inventory(lab, gnd, sph, csv, gpkg)
        out[name] = {"csv": csv, "gpkg": gpkg, "laz": lab, "summary": summary, "inst": inst}
    return out


def test_small_scan_inventory_matches_its_trees(small_scan):
    inv = read_inventory(small_scan["scan"]["csv"])
    assert tuple(pd.read_csv(small_scan["scan"]["csv"]).columns) == INVENTORY_COLUMNS
    truth = pd.read_csv(small_scan["trees"])
    fig, pairs = score_inventory(inv, truth)
    assert fig["trees"] >= 15
    assert fig["matched"] >= fig["trees"] - 1
    # 0.2 deg: a stem at 12 m has 5 cm between points; the fits still hold
    assert fig["dbh_share"] >= 0.8, fig
    assert fig["dbh_rmse_cm"] < 1.5, fig
    assert fig["position_rmse_cm"] < 3.0, fig
    assert fig["extra"] <= 1
    # every row is a stem_instance of the LAZ, with its points
    inst = small_scan["scan"]["inst"]
    ids, counts = np.unique(inst[inst > 0], return_counts=True)
    assert inv["tree_id"].tolist() == ids.tolist()
    assert inv["n_stem_points"].tolist() == counts.tolist()
    assert inv["mean_stem_prob"].to_numpy() == pytest.approx(0.9, abs=1e-6)
    # no made-up numbers: a DBH or a reason, and the quality figures of the DBHs
    has = np.isfinite(inv["dbh_m"])
    assert (inv.loc[has, "dbh_reason"] == "").all()
    assert (inv.loc[~has, "dbh_reason"] != "").all()
    assert (inv.loc[~has, "dbh_method"] == "").all()
    assert inv.loc[has, ["fit_residual_m", "fit_points", "arc_deg"]].notna().all().all()
    assert inv[["x", "y", "z", "base_x", "base_y", "base_z"]].notna().all().all()
    assert (inv.loc[has, "dbh_m"].between(0.05, 1.5)).all()


def test_registered_scan_gives_map_coordinates_and_its_crs(small_scan):
    """The same scan in UTM coordinates: same trees and DBHs, positions moved by the origin."""
    a = read_inventory(small_scan["scan"]["csv"]).set_index("tree_id")
    b = read_inventory(small_scan["reg"]["csv"]).set_index("tree_id")
    assert a.index.equals(b.index)
    has = np.isfinite(a["dbh_m"]) & np.isfinite(b["dbh_m"])
    assert has.sum() >= 0.9 * np.isfinite(a["dbh_m"]).sum()
    np.testing.assert_allclose(b.loc[has, "dbh_m"], a.loc[has, "dbh_m"], atol=0.003)
    for k, o in zip("xyz", MAP_ORIGIN, strict=True):
        np.testing.assert_allclose(b.loc[has, k], a.loc[has, k] + o, atol=0.01)
    np.testing.assert_allclose(b.loc[has, "distance_m"], a.loc[has, "distance_m"], atol=0.01)
    assert small_scan["reg"]["summary"]["crs"] == 32654
    assert small_scan["scan"]["summary"]["crs"] is None


def test_gpkg_is_read_back_by_gdal(small_scan):
    pyogrio = pytest.importorskip("pyogrio", reason="pyogrio (GDAL) is a test dependency")
    from pyogrio.raw import read

    inv = read_inventory(small_scan["reg"]["csv"])
    path = small_scan["reg"]["gpkg"]
    info = pyogrio.read_info(path)
    assert pyogrio.list_layers(path)[:, 0].tolist() == ["trees"]
    assert info["driver"] == "GPKG"
    assert info["geometry_type"] == "Point Z"
    assert info["features"] == len(inv)
    assert info["crs"] == "EPSG:32654"
    assert list(info["fields"]) == list(INVENTORY_COLUMNS)
    meta, _, geom, fields = read(path, return_fids=True)
    pts = np.array([np.frombuffer(g[5:], dtype="<f8") for g in geom])  # ISO WKB Point Z
    np.testing.assert_allclose(pts, inv[["x", "y", "z"]].to_numpy(), atol=1e-4)
    got = dict(zip(meta["fields"], fields, strict=True))
    assert got["tree_id"].tolist() == inv["tree_id"].tolist()
    np.testing.assert_allclose(got["dbh_m"], inv["dbh_m"], atol=1e-4, equal_nan=True)
    assert [v or "" for v in got["dbh_reason"]] == inv["dbh_reason"].tolist()
    # without a CRS in the LAS header: GeoPackage's undefined Cartesian system (srs_id -1),
    # which GDAL reports as its LOCAL_CS
    crs = pyogrio.read_info(small_scan["scan"]["gpkg"])["crs"]
    assert crs is None or "Undefined Cartesian" in crs
    ogrinfo = shutil.which("ogrinfo")
    if ogrinfo:  # GDAL's own command-line reader too, where it is installed
        out = subprocess.run([ogrinfo, "-so", "-al", str(path)], capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        assert f"Feature Count: {len(inv)}" in out.stdout


def test_gpkg_crs_from_the_las_header(tmp_path):
    hdr = laspy.LasHeader(point_format=7, version="1.4")
    assert crs_from_las_header(hdr) is None
    hdr.vlrs.append(WktCoordinateSystemVlr(UTM54N_WKT))
    crs = crs_from_las_header(hdr)
    assert crs.epsg == 32654 and crs.name == "WGS 84 / UTM zone 54N"
    table = pd.DataFrame({"x": [1.0, np.nan], "y": [2.0, 3.0], "z": [0.0, 1.0], "a": ["", "b"]})
    write_points_gpkg(tmp_path / "t.gpkg", table, crs=crs)
    import sqlite3

    con = sqlite3.connect(tmp_path / "t.gpkg")
    assert con.execute("PRAGMA application_id").fetchone()[0] == 0x47504B47
    assert con.execute("SELECT srs_id FROM gpkg_geometry_columns").fetchone()[0] == 32654
    assert con.execute("SELECT count(*) FROM trees WHERE geom IS NULL").fetchone()[0] == 1
    con.close()


# --------------------------------------------------------------------------- scoring


def truth_table() -> pd.DataFrame:
    return pd.DataFrame(
        {
            "tree_id": [1, 2, 3, 4],
            "base_x": [5.0, -8.0, 0.0, 30.0],
            "base_y": [0.0, 3.0, -12.0, 0.0],
            "x": [5.02, -8.0, 0.0, 30.0],
            "y": [0.0, 3.0, -12.0, 0.0],
            "dbh_m": [0.30, 0.20, 0.40, 0.50],
            "n_stem_points": [500, 300, 0, 100],  # tree 3 is hidden, tree 4 beyond 15 m
        }
    )


def inventory_table(rows: list[dict]) -> pd.DataFrame:
    base = {c: np.nan for c in INVENTORY_COLUMNS}
    base.update(dbh_method="", dbh_reason="", fit_points=0, n_stem_points=10)
    return pd.DataFrame([{**base, **r} for r in rows], columns=list(INVENTORY_COLUMNS))


def test_score_inventory_matches_bases_one_to_one():
    inv = inventory_table(
        [
            {"tree_id": 7, "x": 5.03, "y": 0.0, "base_x": 5.1, "base_y": 0.0, "dbh_m": 0.31},
            {"tree_id": 8, "x": 5.3, "y": 0.2, "base_x": 5.3, "base_y": 0.2, "dbh_m": 0.25},
            {"tree_id": 9, "x": -8.0, "y": 3.1, "base_x": -8.0, "base_y": 3.1,
             "dbh_reason": "small_arc"},
            {"tree_id": 10, "x": 9.0, "y": 9.0, "base_x": 9.0, "base_y": 9.0, "dbh_m": 0.2},
        ]
    )  # fmt: skip
    fig, pairs = score_inventory(inv, truth_table())
    assert fig["trees"] == 2  # hidden and far trees are not counted
    assert fig["matched"] == 2 and fig["with_dbh"] == 1
    assert dict(zip(pairs["tree_id"], pairs["row_id"], strict=True)) == {1: 7, 2: 9}
    assert fig["dbh_share"] == 0.5
    assert fig["dbh_rmse_cm"] == pytest.approx(1.0)
    assert fig["dbh_bias_cm"] == pytest.approx(1.0)
    assert fig["position_rmse_cm"] == pytest.approx(1.0)
    assert fig["extra"] == 2  # rows 8 (a second stem near tree 1) and 10
    none, _ = score_inventory(inv.iloc[:0], truth_table())
    assert none["matched"] == 0 and none["dbh_share"] == 0 and math.isnan(none["dbh_rmse_cm"])


def test_inventory_metrics_with_a_peer_and_a_scan_without_truth(tmp_path):
    truth = tmp_path / "a.trees.csv"
    truth_table().to_csv(truth, index=False)
    ours = inventory_table(
        [{"tree_id": 1, "x": 5.02, "y": 0.0, "base_x": 5.0, "base_y": 0.0, "dbh_m": 0.30,
          "dbh_method": "cylinder", "mean_stem_prob": 0.8}]
    )  # fmt: skip
    peer = inventory_table(
        [{"tree_id": 1, "x": 5.1, "y": 0.0, "base_x": 5.1, "base_y": 0.0, "dbh_m": 0.34,
          "dbh_method": "3dfin"}]
    )  # fmt: skip
    ours.to_csv(tmp_path / "ours.csv", index=False, na_rep="")
    peer.to_csv(tmp_path / "peer.csv", index=False, na_rep="")
    entries = [
        {"model": "dataset1", "scan": "a", "inventory": tmp_path / "ours.csv", "truth": truth},
        {"model": "dataset1", "scan": "real", "inventory": tmp_path / "ours.csv", "truth": None},
        {"model": "3dfin", "scan": "a", "inventory": tmp_path / "peer.csv", "truth": truth},
    ]
    out = tmp_path / "inventory_metrics.csv"
    df = write_inventory_metrics(entries, out)
    back = pd.read_csv(out)
    assert tuple(back.columns) == METRICS_COLUMNS
    assert back[["model", "scan"]].values.tolist() == [
        ["dataset1", "a"], ["3dfin", "a"], ["dataset1", "all"], ["3dfin", "all"]
    ]  # fmt: skip
    row = df.set_index(["model", "scan"]).loc[("3dfin", "all")]
    assert row["dbh_rmse_cm"] == pytest.approx(4.0) and row["with_dbh"] == 1
    bad = tmp_path / "bad.csv"
    ours.drop(columns=["arc_deg"]).to_csv(bad, index=False)
    with pytest.raises(FormatError, match="lacks column.*arc_deg"):
        read_inventory(bad)


def test_scanner_position_undoes_the_pose(tmp_path):
    path = tmp_path / "s.parquet"
    meta = {
        "cubeseg.origin": json.dumps([1.0, 0.0, 0.5]),
        "cubeseg.pose": json.dumps(
            {"rotation": [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)],
             "translation": [100.0, 200.0, 10.0]}
        ),
    }  # fmt: skip
    pq.write_table(pa.table({"x": [0.0]}).replace_schema_metadata(meta), path)
    # 90 deg about z takes the origin (1, 0) to (0, 1); then the translation
    np.testing.assert_allclose(scanner_position(path), [100.0, 201.0, 10.5], atol=1e-12)


def test_inventory_refuses_files_of_another_scan(small_scan, tmp_path):
    other = tmp_path / "other.parquet"
    pq.write_table(pa.table({"x": np.zeros(10)}), other)
    with pytest.raises(FormatError, match="not of the same scan"):
        write_inventory(
            small_scan["scan"]["laz"],
            small_scan["dir"] / "scan.ground.parquet",
            other,
            tmp_path / "x.csv",
        )
    assert not (tmp_path / "x.csv").exists()


# --------------------------------------------------------------------------- a real scan


def test_inventory_of_the_real_e57_scan(data_dir, tmp_path):
    """The pump-room E57 (no trees, no pose): vertical pipes and tanks as instances."""
    src = data_dir / "e57-pump" / "pumpAVisualReferenceImage.e57"
    sph, gnd, lab = tmp_path / "p.parquet", tmp_path / "g.parquet", tmp_path / "p.laz"
    write_spherical(src, sph, scan_name="pump")
    write_ground(sph, gnd)
    cols = pq.read_table(sph, columns=["x", "y", "z", "valid"])
    n = cols.num_rows
    ground, height = read_ground(gnd, n)
    xyz = np.column_stack([cols.column(c).to_numpy() for c in "xyz"])
    cand = np.flatnonzero(cols.column("valid").to_numpy() & ~ground & (height < 3.0))
    cl = cluster_points(xyz[cand], 0.1, 200)
    inst = np.zeros(n, np.uint32)
    inst[cand[cl >= 0]] = cl[cl >= 0] + 1
    write_labeled_las(
        src, lab,
        {"stem_prob": np.full(n, np.nan, np.float32), "stem_label": (inst > 0).astype(np.uint8),
         "n_views": np.ones(n, np.uint8), "stem_instance": inst},
    )  # fmt: skip
    summary = write_inventory(lab, gnd, sph, tmp_path / "p.csv", tmp_path / "p.gpkg")
    inv = read_inventory(tmp_path / "p.csv")
    assert summary["rows"] == len(inv) == int(inst.max()) > 0
    assert inv[["x", "y", "z", "base_x", "base_y", "base_z", "distance_m"]].notna().all().all()
    assert inv["mean_stem_prob"].isna().all()  # no probability: empty, not made up
    has = np.isfinite(inv["dbh_m"])
    assert (inv.loc[has, "dbh_m"].between(0.05, 1.5)).all()
    assert (inv.loc[~has, "dbh_reason"] != "").all()
    assert summary["crs"] is None


def test_config_schema_defaults_are_the_library_defaults(repo_root):
    import yaml

    schema = yaml.safe_load((repo_root / "workflow/schemas/config.schema.yaml").read_text())
    props = schema["properties"]["inventory"]["properties"]
    assert set(props) == set(INVENTORY_DEFAULTS) | {"match_distance_m"}
    for key, value in INVENTORY_DEFAULTS.items():
        assert props[key]["default"] == value, key
