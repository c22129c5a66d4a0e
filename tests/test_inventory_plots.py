"""Tests of the inventory of plots of several registered stations: the fits with each point's
own station, stems seen from 1, 2 and 4 stations with registration errors, and
write_plot_inventory through a real plot LAZ (``docs/inventory.md``, "Plots of several
stations")."""

from __future__ import annotations

import json
import math

import laspy
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from inventory_helpers import SQUARE_STATIONS, StationPlot, errors, station_plot

from cubeseg.errors import FormatError
from cubeseg.inventory.fitting import arc_coverage_deg, fit_circle
from cubeseg.inventory.inventory import tree_inventory, write_plot_inventory
from cubeseg.inventory.stem import measure_stem
from cubeseg.inventory.table import INVENTORY_COLUMNS, read_inventory
from cubeseg.io.stores import read_ground, write_ground_file

# --------------------------------------------------------------------------- fits


def test_arc_coverage_of_several_stations_is_the_union_of_their_arcs():
    t = np.radians(np.r_[np.linspace(0, 20, 30), np.linspace(150, 170, 30)])
    xy = np.column_stack([np.cos(t), np.sin(t)])
    groups = np.repeat([0, 1], 30)
    # one scanner: the whole span between the slivers; two stations: the two slivers
    assert arc_coverage_deg(xy, (0, 0)) == pytest.approx(170.0)
    assert arc_coverage_deg(xy, (0, 0), groups) == pytest.approx(40.0)
    assert arc_coverage_deg(xy, (0, 0), np.zeros(60, int)) == arc_coverage_deg(xy, (0, 0))
    # overlapping arcs, one across the +-180 deg wrap: 140..220 and 200..300 -> 160
    t = np.radians(np.r_[np.linspace(140, 220, 40), np.linspace(200, 300, 40)])
    xy = np.column_stack([np.cos(t), np.sin(t)])
    assert arc_coverage_deg(xy, (0, 0), groups=np.repeat([3, 7], 40)) == pytest.approx(160.0)


def test_fit_circle_keeps_each_points_side_facing_its_own_station():
    """Points behind the stem as station A sees it are not A's surface, but they are the
    surface that station B, on the other side, sees."""
    rng = np.random.default_rng(11)
    centre, r = np.array([3.0, 0.0]), 0.1
    a, b = np.array([0.0, 0.0]), np.array([6.0, 0.0])
    t_near = np.radians(rng.uniform(130, 230, 120))  # the side facing A (towards -x)
    t_far = np.radians(rng.uniform(-50, 50, 120))  # the side facing B
    near = centre + r * np.column_stack([np.cos(t_near), np.sin(t_near)])
    far = centre + r * np.column_stack([np.cos(t_far), np.sin(t_far)])
    xy = np.vstack([near, far]) + rng.normal(0, 0.002, (240, 2))
    # all of them said to be A's: the far side cannot be A's stem
    only_a = fit_circle(xy, viewpoint=np.tile(a, (240, 1)), seed=3)
    assert only_a.inliers[120:].sum() == 0 and only_a.arc_deg < 110
    # each with its own station: the whole circle
    views = np.vstack([np.tile(a, (120, 1)), np.tile(b, (120, 1))])
    both = fit_circle(xy, viewpoint=views, seed=3)
    assert both.inliers.sum() >= 235
    assert both.arc_deg == pytest.approx(200.0, abs=5)  # 100 + 100 degrees
    assert abs(both.r - r) < 0.001 and math.hypot(both.cx - 3.0, both.cy) < 0.001
    with pytest.raises(ValueError, match="viewpoint has shape"):
        fit_circle(xy, viewpoint=views[:10])


# --------------------------------------------------------------------------- stems


def _table(plot: StationPlot, **settings) -> pd.DataFrame:
    return tree_inventory(
        plot.xyz, plot.height, plot.instance, stations=plot.station,
        scanners_xy=plot.scanners_xy, **settings,
    )  # fmt: skip


def test_one_station_through_stations_is_the_single_scan_table():
    plot = station_plot(np.random.default_rng(21), SQUARE_STATIONS[1:2], n_stems=8)
    single = tree_inventory(plot.xyz, plot.height, plot.instance, scanner_xy=SQUARE_STATIONS[1])
    assert _table(plot).equals(single)
    assert _table(plot, method="circle").equals(
        tree_inventory(
            plot.xyz, plot.height, plot.instance, scanner_xy=SQUARE_STATIONS[1], method="circle"
        )
    )
    # a stem of a plot seen from one station only: that station's row, exactly
    m = plot.instance == 3
    per_point = np.tile(SQUARE_STATIONS[1], (int(m.sum()), 1))
    row = measure_stem(plot.xyz[m], plot.height[m], scanner_xy=per_point)
    assert pd.Series(row).equals(
        pd.Series(measure_stem(plot.xyz[m], plot.height[m], scanner_xy=SQUARE_STATIONS[1]))
    )


@pytest.fixture(scope="module")
def station_tables():
    """Three plots of 20 stems (DBH 0.1-0.6 m, 4 m around the centre of a 14 m square of
    stations), each seen from 1, 2 (opposite corners) and 4 stations, 3 mm and 0.003 deg of
    registration error per station; once fully visible, once with 30 % of the views of a
    stem cut to a sliver (an occluder in front of it)."""
    out = {}
    for hidden in (0.0, 0.3):
        for s in (1, 2, 4):
            plots = [
                station_plot(np.random.default_rng(seed), SQUARE_STATIONS[:s], hidden=hidden)
                for seed in range(3)
            ]
            out[hidden, s] = [(p, _table(p)) for p in plots]
    return out


def _pooled(pairs) -> dict[str, np.ndarray]:
    """Per stem of the pooled plots: DBH error, position error (m) and whether it has a DBH."""
    d_err, p_err, has = [], [], []
    for plot, table in pairs:
        t = table.set_index("tree_id").reindex(np.arange(1, len(plot.dbh) + 1))
        d_err.append(t["dbh_m"].to_numpy() - plot.dbh)
        p_err.append(np.hypot(*(t[["x", "y"]].to_numpy() - plot.centres).T))
        has.append(np.isfinite(t["dbh_m"].to_numpy()))
    return {"dbh": np.concatenate(d_err), "pos": np.concatenate(p_err), "has": np.concatenate(has)}


def _rms(v: np.ndarray) -> float:
    return float(np.sqrt(np.mean(v**2)))


def test_more_stations_measure_stems_at_least_as_well(station_tables):
    """Every stem fully visible from each station: a DBH from each; the whole circle from
    several sides, whose accuracy the registration error (3 mm) limits, against the
    half circle of one side."""
    got = {s: _pooled(station_tables[0.0, s]) for s in (1, 2, 4)}
    assert all(got[s]["has"].all() for s in got)
    dbh = {s: _rms(got[s]["dbh"]) for s in got}
    pos = {s: _rms(got[s]["pos"]) for s in got}
    assert dbh[4] <= dbh[2] <= dbh[1], dbh
    assert pos[4] <= pos[2] <= pos[1], pos
    assert dbh[4] < 0.003 and pos[4] < 0.003  # m
    assert np.abs(got[4]["dbh"]).max() < 0.006
    # the extra sides also take out one side's worst errors (thin stems far away)
    assert np.abs(got[2]["dbh"]).max() < np.abs(got[1]["dbh"]).max()


def test_stems_hidden_from_one_station_get_a_dbh_from_another(station_tables):
    got = {s: _pooled(station_tables[0.3, s]) for s in (1, 2, 4)}
    share = {s: got[s]["has"].mean() for s in got}
    assert share[1] < 0.8 < share[2] < share[4], share
    # the stems one station measures alone are measured as well or better with more
    one = got[1]["has"]
    assert got[2]["has"][one].all() and got[4]["has"][one].all()
    assert _rms(got[4]["dbh"][one]) <= _rms(got[1]["dbh"][one])
    assert _rms(got[4]["pos"][one]) <= _rms(got[1]["pos"][one])
    # no DBH is made up from two slivers: every DBH within 2 cm
    assert all(np.abs(got[s]["dbh"][got[s]["has"]]).max() < 0.02 for s in got)


def test_a_stem_hidden_on_one_side_from_a_but_seen_from_b():
    rng = np.random.default_rng(31)
    a, b = SQUARE_STATIONS[0], SQUARE_STATIONS[1]
    plot = station_plot(rng, np.vstack([a, b]), n_stems=1, spread_m=1.0, dbh_range=(0.3, 0.3))
    seen_a = plot.station == 0
    # from A only the edge of the stem: the rest hidden behind an occluder
    c = plot.centres[0]
    side = np.array([-(c - a)[1], (c - a)[0]]) / math.hypot(*(c - a))
    sliver = seen_a & ((plot.xyz[:, :2] - c) @ side > 0.05)  # a third of its width
    keep = sliver | ~seen_a
    xyz, h, inst, st = plot.xyz[keep], plot.height[keep], plot.instance[keep], plot.station[keep]
    alone = measure_stem(xyz[st == 0], h[st == 0], scanner_xy=a)
    assert math.isnan(alone["dbh_m"]) and alone["dbh_reason"] == "no_circle"
    row = tree_inventory(xyz, h, inst, stations=st, scanners_xy=plot.scanners_xy).iloc[0]
    assert row["dbh_m"] == pytest.approx(0.3, abs=0.005)
    assert math.hypot(row["x"] - c[0], row["y"] - c[1]) < 0.005
    assert row["distance_m"] == pytest.approx(
        min(math.hypot(*(c - a)), math.hypot(*(c - b))), abs=0.01
    )


def test_tree_inventory_checks_the_stations():
    plot = station_plot(np.random.default_rng(41), SQUARE_STATIONS[:2], n_stems=2)
    args = (plot.xyz, plot.height, plot.instance)
    with pytest.raises(ValueError, match="stations needs scanners_xy"):
        tree_inventory(*args, stations=plot.station)
    with pytest.raises(ValueError, match="not both"):
        tree_inventory(
            *args, scanner_xy=(0, 0), stations=plot.station, scanners_xy=plot.scanners_xy
        )
    with pytest.raises(ValueError, match="scanners_xy holds 1 stations"):
        tree_inventory(*args, stations=plot.station, scanners_xy=plot.scanners_xy[:1])
    with pytest.raises(ValueError, match="expected .* integers"):
        tree_inventory(*args, stations=plot.station[:-1], scanners_xy=plot.scanners_xy)


# --------------------------------------------------------------------------- a plot LAZ


def _write_plot(d, plot: StationPlot, *, with_station: bool = True):
    """A plot's labelled LAZ (stem points and a ring of ground points per station, station
    by station), and each station's ground Parquet and spherical Parquet (its metadata)."""
    rng = np.random.default_rng(7)
    pieces, grounds, sphericals = [], [], []
    for k, sxy in enumerate(plot.scanners_xy):
        stem = plot.station == k
        t, dist = rng.uniform(0, 2 * np.pi, 3000), rng.uniform(1.0, 9.0, 3000)
        gxyz = np.column_stack([sxy + np.column_stack([dist * np.cos(t), dist * np.sin(t)]),
                                rng.normal(0, 0.01, 3000)])  # fmt: skip
        xyz = np.vstack([plot.xyz[stem], gxyz])
        inst = np.r_[plot.instance[stem], np.zeros(3000, np.int64)].astype(np.uint32)
        ground = np.r_[np.zeros(stem.sum(), bool), np.ones(3000, bool)]
        pieces.append((xyz, inst, np.full(len(xyz), k, np.uint8)))
        g, sph = d / f"st{k}.ground.parquet", d / f"st{k}.parquet"
        write_ground_file(g, ground, xyz[:, 2].astype(np.float32), method="test", params={})
        meta = {"cubeseg.origin": json.dumps([float(sxy[0]), float(sxy[1]), 1.5])}
        pq.write_table(pa.table({"x": xyz[:, 0]}).replace_schema_metadata(meta), sph)
        grounds.append(g)
        sphericals.append(sph)
    xyz, inst, station = (np.concatenate(p) for p in zip(*pieces, strict=True))
    hdr = laspy.LasHeader(point_format=6, version="1.4")
    hdr.scales, hdr.offsets = np.full(3, 1e-4), np.array([-20.0, -20.0, -5.0])
    hdr.add_extra_dims(
        [laspy.ExtraBytesParams("stem_instance", np.uint32),
         laspy.ExtraBytesParams("stem_prob", np.float32)]
        + ([laspy.ExtraBytesParams("station", np.uint8)] if with_station else [])
    )  # fmt: skip
    las = laspy.LasData(hdr)
    las.x, las.y, las.z = xyz.T
    las.stem_instance = inst
    las.stem_prob = np.where(inst > 0, 0.8, 0.2).astype(np.float32)
    if with_station:
        las.station = station
    path = d / ("plot.laz" if with_station else "nostation.laz")
    las.write(str(path))
    return path, grounds, sphericals


@pytest.fixture(scope="module")
def plot_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("plot")
    plot = station_plot(np.random.default_rng(51), SQUARE_STATIONS[:2], n_stems=6)
    return d, plot, *_write_plot(d, plot)


def test_write_plot_inventory_through_a_plot_laz(plot_files):
    d, plot, laz, grounds, sphericals = plot_files
    summary = write_plot_inventory(laz, grounds, sphericals, d / "plot.csv", d / "plot.gpkg")
    assert summary["stations"] == 2 and summary["rows"] == 6 == summary["with_dbh"]
    assert summary["trees_seen_by_several"] == 6
    assert summary["n_points"] == len(plot.xyz) + 6000 and summary["n_ground_points"] == 6000
    assert tuple(pd.read_csv(d / "plot.csv").columns) == INVENTORY_COLUMNS
    inv = read_inventory(d / "plot.csv")
    e = errors(inv, plot)
    assert e["share"] == 1.0 and e["dbh_rmse_cm"] < 0.5 and e["position_rmse_cm"] < 0.5
    assert (inv["mean_stem_prob"] - 0.8).abs().max() < 1e-6
    # the same as tree_inventory on the points read back, with each one's station
    las = laspy.read(str(laz))
    counts = np.bincount(np.asarray(las.station))
    stem = np.asarray(las.stem_instance) > 0
    xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])
    height = np.concatenate([read_ground(g, n)[1] for g, n in zip(grounds, counts, strict=True)])
    direct = tree_inventory(
        xyz[stem], height[stem], np.asarray(las.stem_instance)[stem],
        np.asarray(las.stem_prob)[stem], ground_xyz=xyz[~stem],
        stations=np.asarray(las.station)[stem], scanners_xy=plot.scanners_xy,
    )  # fmt: skip
    np.testing.assert_allclose(inv["dbh_m"], direct["dbh_m"], atol=1e-4)
    np.testing.assert_allclose(inv[["x", "y", "z"]], direct[["x", "y", "z"]], atol=1e-4)


def test_write_plot_inventory_refuses_files_that_disagree(plot_files, tmp_path):
    d, plot, laz, grounds, sphericals = plot_files
    out = tmp_path / "x.csv"
    nostation, *_ = _write_plot(tmp_path, plot, with_station=False)
    with pytest.raises(FormatError, match="no station dimension"):
        write_plot_inventory(nostation, grounds, sphericals, out)
    # the stations' files in the wrong order: the points are not in that station order
    counts = [pq.read_metadata(p).num_rows for p in sphericals]
    assert counts[0] != counts[1]
    with pytest.raises(
        FormatError,
        match=r"has station \d, but it is point \d+ of station \d "
        r"\(.*ground\.parquet.*station order",
    ):
        write_plot_inventory(laz, grounds[::-1], sphericals[::-1], out)
    with pytest.raises(FormatError, match=r"has \d+ points but its stations' spherical"):
        write_plot_inventory(laz, grounds[:1], sphericals[:1], out)
    with pytest.raises(FormatError, match=r"st1\.ground\.parquet.*out of step"):
        write_plot_inventory(laz, grounds[::-1], sphericals, out)
    with pytest.raises(ValueError, match="one of each per station"):
        write_plot_inventory(laz, grounds, sphericals[:1], out)
    assert not out.exists()
