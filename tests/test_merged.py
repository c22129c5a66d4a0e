"""A merged cloud labelled through virtual stations (cubeseg.projection.merged,
cubeseg.inventory.merged; docs/plots.md)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import laspy
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from inventory_helpers import SQUARE_STATIONS, errors, station_plot

from cubeseg.errors import ConfigError, FormatError
from cubeseg.inventory.inventory import tree_inventory
from cubeseg.inventory.merged import write_merged_inventory
from cubeseg.io.stores import write_ground_file
from cubeseg.projection.fuse import PlotSettings, fuse_probabilities
from cubeseg.projection.merged import ViewpointSums, label_merged

VIEWPOINTS = np.array([[-2.0, -2.0, 1.5], [3.0, -2.0, 1.5], [0.0, 3.0, 1.5]])
STEM_XY, STEM_R = np.array([1.0, 1.0]), 0.15
#: Each viewpoint's probability of the stem points it labels directly; a hidden stem
#: point borrows 0.2 (its occluders' label), a ground point gets 0.1.
DIRECT_P = (0.9, 0.8, 0.7)


# --------------------------------------------------------------------------- the rule


def test_direct_views_beat_borrowed_ones_and_average_among_themselves() -> None:
    nan = np.nan
    prob = np.array([[0.9, 0.2, 0.6, nan, 0.3], [0.5, 0.4, 0.7, nan, nan],
                     [0.1, 0.9, nan, nan, 0.1]], dtype=np.float32)  # fmt: skip
    direct = np.array([[1, 0, 0, 0, 1], [1, 1, 0, 0, 0], [0, 0, 0, 0, 0]], dtype=np.uint8)
    views = np.isfinite(prob).astype(np.uint8)
    sums = ViewpointSums(5)
    for v in range(3):
        sums.add(v, prob[v], views[v], direct[v], np.full(5, 1.0 + v, np.float32))
    fused = sums.fused()
    # point 0: direct in 0 and 1 (0.9, 0.5), borrowed 0.1 in 2 -> the direct mean 0.7
    # point 1: direct in 1 only (0.4); 0.2 and 0.9 borrowed are outvoted -> 0.4
    # point 2: direct in none -> the mean of the borrowed 0.6, 0.7; point 3: NaN
    # point 4: direct in 0 (0.3), viewpoint 2's 0.1 borrowed -> 0.3
    np.testing.assert_allclose(fused, [0.7, 0.4, 0.65, nan, 0.3], rtol=1e-6)
    np.testing.assert_array_equal(sums.directly_labelled, [1, 1, 0, 0, 1])
    # the nearest direct viewpoint (ranges 1, 2, 3), else the nearest: viewpoint 0
    np.testing.assert_array_equal(sums.station, [0, 1, 0, 0, 0])
    np.testing.assert_array_equal(sums.n_direct, direct.sum(axis=0))
    np.testing.assert_array_equal(sums.n_views, views.sum(axis=0))
    assert sums.direct_counts == [2, 2, 0]


def test_the_station_is_the_nearest_direct_viewpoint_even_behind_a_nearer_one() -> None:
    sums = ViewpointSums(3)
    ones = np.ones(3, np.uint8)
    sums.add(0, np.float32([0.5] * 3), ones, np.uint8([0, 1, 0]), np.float32([1, 1, 1]))
    sums.add(1, np.float32([0.5] * 3), ones, np.uint8([1, 1, 0]), np.float32([9, 0.5, 0.5]),
             valid=np.array([True, True, False]))  # fmt: skip
    sums.add(2, np.float32([0.5] * 3), ones, np.uint8([1, 0, 0]), np.float32([4, 0.1, 2]))
    # point 0: direct from 1 (9 m) and 2 (4 m): 2, though 0 is nearer (hidden from it)
    # point 1: direct from 0 (1 m) and 1 (0.5 m): 1; 2 is nearer but not direct
    # point 2: direct from none: the nearest valid one, 0 (1 m; 1 is invalid there)
    np.testing.assert_array_equal(sums.station, [2, 1, 0])


# --------------------------------------------------------------------------- files


@dataclass(frozen=True)
class MergedFiles:
    xyz: np.ndarray
    stem: np.ndarray  # (N,) bool, the stem points
    valid: np.ndarray  # (N,) bool, valid in every viewpoint
    prob: np.ndarray  # (V, N) each viewpoint's stem_prob
    direct: np.ndarray  # (V, N) each viewpoint's n_direct
    merged: Path
    labeled: list[Path]
    sphericals: list[Path]
    ground: Path


def _cloud() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground on a 6 x 6 m grid, one stem, and three points no viewpoint holds valid."""
    g = np.arange(-3.0, 3.0, 0.1)
    gx, gy = np.meshgrid(g, g)
    ground = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    t, z = np.meshgrid(np.linspace(0, 2 * math.pi, 40, endpoint=False), np.arange(0.2, 3.0, 0.05))
    stem = np.column_stack([STEM_XY[0] + STEM_R * np.cos(t.ravel()),
                            STEM_XY[1] + STEM_R * np.sin(t.ravel()), z.ravel()])  # fmt: skip
    bad = np.array([[5.0, 5.0, 0.0], [5.1, 5.0, 0.0], [5.2, 5.0, 0.0]])
    xyz = np.vstack([ground, stem, bad])
    n_g, n_s = len(ground), len(stem)
    is_stem = np.r_[np.zeros(n_g, bool), np.ones(n_s, bool), np.zeros(3, bool)]
    valid = np.r_[np.ones(n_g + n_s, bool), np.zeros(3, bool)]
    return xyz, is_stem, valid


def _labels(xyz: np.ndarray, stem: np.ndarray, valid: np.ndarray, v: int):
    """Viewpoint ``v``'s stem_prob and n_direct: a stem point facing it is direct, with
    DIRECT_P[v]; one facing away borrows 0.2; the top 20 cm is hidden from all (borrowed
    0.6 + 0.1 v); ground points are direct, 0.1; invalid points NaN."""
    to_vp = VIEWPOINTS[v, :2] - xyz[:, :2]
    normal = xyz[:, :2] - STEM_XY
    facing = (to_vp * normal).sum(axis=1) > 0
    top = xyz[:, 2] > 2.8
    prob = np.where(stem, np.where(facing & ~top, DIRECT_P[v], 0.2), 0.1)
    prob = np.where(stem & top, 0.6 + 0.1 * v, prob)
    direct = np.where(stem, facing & ~top, True) & valid
    prob = np.where(valid, prob, np.nan).astype(np.float32)
    return prob, direct.astype(np.uint8)


def _write_las(path: Path, xyz: np.ndarray, **dims: np.ndarray) -> Path:
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.scales, header.offsets = np.full(3, 0.0001), np.array([-10.0, -10.0, -5.0])
    header.add_extra_dims([laspy.ExtraBytesParams("tree_id", np.int32)]
                          + [laspy.ExtraBytesParams(k, v.dtype) for k, v in dims.items()])  # fmt: skip
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz.T
    las.red = las.green = las.blue = np.arange(len(xyz), dtype=np.uint16)
    las.classification = np.full(len(xyz), 5, np.uint8)
    las.tree_id = np.arange(len(xyz), dtype=np.int32) % 7
    for k, v in dims.items():
        las[k] = v
    las.write(str(path))
    return path


def _range(xyz: np.ndarray, origin: np.ndarray) -> np.ndarray:
    return np.sqrt(((xyz - origin) ** 2).sum(axis=1)).astype(np.float32)


def _spherical(path: Path, xyz: np.ndarray, origin: np.ndarray, valid: np.ndarray) -> Path:
    rng = _range(xyz, origin)
    meta = {"cubeseg.origin": json.dumps(origin.tolist())}
    table = pa.table({"range": pa.array(rng), "valid": pa.array(valid)})
    pq.write_table(table.replace_schema_metadata(meta), path)
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> MergedFiles:
    d = tmp_path_factory.mktemp("merged")
    xyz, stem, valid = _cloud()
    merged = _write_las(d / "merged.laz", xyz)
    xyz = laspy.read(str(merged)).xyz  # the file's own coordinates
    labeled, sphericals, probs, directs = [], [], [], []
    for v in range(3):
        prob, direct = _labels(xyz, stem, valid, v)
        views = valid.astype(np.uint8)
        labeled.append(_write_las(
            d / f"vp{v}.laz", xyz, stem_prob=prob, stem_label=(prob >= 0.5).astype(np.uint8),
            n_views=views, n_direct=direct, stem_instance=np.zeros(len(xyz), np.uint32),
        ))  # fmt: skip
        sphericals.append(_spherical(d / f"vp{v}.parquet", xyz, VIEWPOINTS[v], valid))
        probs.append(prob)
        directs.append(direct)
    ground = d / "merged.ground.parquet"
    write_ground_file(ground, ~stem & valid, xyz[:, 2].astype(np.float32), method="test",
                      params={})  # fmt: skip
    return MergedFiles(xyz, stem, valid, np.array(probs), np.array(directs), merged, labeled,
                       sphericals, ground)  # fmt: skip


def test_label_merged_fuses_assigns_and_keeps_every_point_and_field(files, tmp_path) -> None:
    out = tmp_path / "out.laz"
    names = ["vp0", "vp1", "vp2"]
    summary = label_merged(names, files.labeled, files.sphericals, files.merged, out,
                           PlotSettings(voxel_m=0), ground=files.ground)  # fmt: skip
    las, src = laspy.read(str(out)), laspy.read(str(files.merged))
    n = len(files.xyz)
    assert len(las.points) == n == summary["n_points"]
    for name in src.point_format.dimension_names:  # every source field, as it was
        np.testing.assert_array_equal(las[name], src[name], err_msg=name)
    dims = {"stem_prob": np.float32, "stem_label": np.uint8, "n_views": np.uint8,
            "n_direct": np.uint8, "stem_instance": np.uint32, "station": np.uint8}  # fmt: skip
    for name, dtype in dims.items():
        assert las[name].dtype == dtype, name
    # the fusion: the mean of the direct views, else of the borrowed ones, else NaN
    d = files.direct.astype(bool)
    b = ~d & np.isfinite(files.prob)  # the borrowed values
    with np.errstate(invalid="ignore"):
        want = np.where(d.any(0), np.where(d, files.prob, 0).sum(0) / d.sum(0),
                        np.where(b, files.prob, 0).sum(0) / b.sum(0))  # fmt: skip
    np.testing.assert_allclose(las.stem_prob, want, rtol=1e-6)
    assert np.isnan(las.stem_prob[~files.valid]).all()
    top = files.stem & (files.xyz[:, 2] > 2.8)
    np.testing.assert_allclose(las.stem_prob[top], 0.7, rtol=1e-6)  # 0.6, 0.7, 0.8 borrowed
    np.testing.assert_array_equal(las.n_direct, files.direct.sum(0))
    np.testing.assert_array_equal(las.n_views, 3 * files.valid)
    # the direct share: every valid point but the stem's top
    share = np.count_nonzero(files.valid & ~top) / n
    assert summary["direct_share"] == pytest.approx(share)
    assert summary["n_direct"] == np.count_nonzero(files.valid & ~top)
    assert summary["direct_per_viewpoint"] == [int(c) for c in d.sum(1)]
    assert summary["n_unlabelled"] == 3 and summary["n_borrowed"] == np.count_nonzero(top)
    # stations: the nearest direct viewpoint, else the nearest valid one
    dist = np.array([_range(files.xyz, o) for o in VIEWPOINTS])  # ties: the first
    fallback = np.argmin(dist, axis=0)
    want_station = np.where(d.any(0), np.argmin(np.where(d, dist, np.inf), axis=0), fallback)
    want_station[~files.valid] = 0
    np.testing.assert_array_equal(las.station, want_station)
    # labels: the stem (fused >= 0.5 everywhere on it) is one instance, the ground none
    assert (las.stem_label[files.stem] == 1).all() and (las.stem_label[~files.stem] == 0).all()
    assert np.unique(las.stem_instance[files.stem]).tolist() == [1]
    assert summary["n_stem"] == files.stem.sum() and summary["n_instances"] == 1
    np.testing.assert_allclose(summary["viewpoints"], VIEWPOINTS)


def test_the_cube_mean_comes_on_top_of_the_point_rule(files, tmp_path) -> None:
    names = ["vp0", "vp1", "vp2"]
    point, cubes = tmp_path / "point.laz", tmp_path / "cubes.laz"
    label_merged(names, files.labeled, files.sphericals, files.merged, point,
                 PlotSettings(voxel_m=0))  # fmt: skip
    summary = label_merged(names, files.labeled, files.sphericals, files.merged, cubes)
    p, c = laspy.read(str(point)), laspy.read(str(cubes))
    xyz = np.where(files.valid[:, None], files.xyz, np.nan)
    want = fuse_probabilities(xyz, np.asarray(p.stem_prob), 0.05)
    np.testing.assert_allclose(c.stem_prob, want, rtol=1e-6)
    assert not np.allclose(c.stem_prob[files.valid], p.stem_prob[files.valid])
    with np.errstate(invalid="ignore"):
        changed = (np.asarray(p.stem_prob) >= 0.5) != (np.asarray(c.stem_prob) >= 0.5)
    assert summary["n_changed"] == np.count_nonzero(changed)


def test_label_merged_writes_las_classes_and_forbids_ground(files, tmp_path) -> None:
    out = tmp_path / "classes.laz"
    cfg = PlotSettings(
        voxel_m=0, threshold=0.05, las_classes={"enabled": True, "stem": 64, "stem_legacy": 5}
    )
    summary = label_merged(["a", "b", "c"], files.labeled, files.sphericals, files.merged, out,
                           cfg, ground=files.ground)  # fmt: skip
    las = laspy.read(str(out))
    ground = ~files.stem & files.valid
    assert summary["n_ground_unlabelled"] == ground.sum()  # all at 0.1 >= 0.05
    assert (las.stem_label[ground] == 0).all()
    np.testing.assert_array_equal(las.classification[ground], 2)
    np.testing.assert_array_equal(las.classification[files.stem], 64)
    np.testing.assert_array_equal(las.source_classification, 5)


def test_label_merged_refuses_viewpoints_of_another_cloud(files, tmp_path) -> None:
    short = _write_las(tmp_path / "short.laz", files.xyz[:10], stem_prob=np.zeros(10, np.float32),
                       n_views=np.zeros(10, np.uint8), n_direct=np.zeros(10, np.uint8))  # fmt: skip
    out = tmp_path / "x.laz"
    with pytest.raises(FormatError, match=r"merged\.laz has \d+ points but viewpoint 1's "
                       r"labelled scan .*short\.laz 10"):  # fmt: skip
        label_merged(["a", "b"], [files.labeled[0], short], files.sphericals[:2], files.merged,
                     out)  # fmt: skip
    own = _write_las(tmp_path / "own.laz", files.xyz, station=np.zeros(len(files.xyz), np.uint8))
    with pytest.raises(FormatError, match=r"own\.laz: .* dimension 'station'"):
        label_merged(["a", "b", "c"], files.labeled, files.sphericals, own, out)
    with pytest.raises(ConfigError, match="one of each per viewpoint"):
        label_merged(["a", "b"], files.labeled, files.sphericals[:2], files.merged, out)
    with pytest.raises(ConfigError, match="not unique"):
        label_merged(["a", "a"], files.labeled[:2], files.sphericals[:2], files.merged, out)
    with pytest.raises(
        ValueError, match=r"merged cloud .*merged\.laz: the cloud spans .* too many"
    ):
        label_merged(["vp0", "vp1", "vp2"], files.labeled, files.sphericals, files.merged, out,
                     PlotSettings(voxel_m=1e-9))  # fmt: skip
    assert not out.exists()


# --------------------------------------------------------------------------- inventory


def _merged_inventory_files(d: Path, with_station: bool = True):
    """A labelled merged cloud of stems seen from two viewpoints, plus ground, with its
    ground file and the viewpoints' spherical Parquets (each of every point)."""
    plot = station_plot(np.random.default_rng(51), SQUARE_STATIONS[:2], n_stems=6)
    rng = np.random.default_rng(7)
    t, dist = rng.uniform(0, 2 * np.pi, 4000), rng.uniform(1.0, 12.0, 4000)
    gxyz = np.column_stack([dist * np.cos(t), dist * np.sin(t), rng.normal(0, 0.01, 4000)])
    xyz = np.vstack([plot.xyz, gxyz])
    n_stem = len(plot.xyz)
    inst = np.r_[plot.instance, np.zeros(4000, np.int64)].astype(np.uint32)
    station = np.r_[plot.station, (gxyz[:, 0] > 0).astype(np.uint8)]
    ground = np.r_[np.zeros(n_stem, bool), np.ones(4000, bool)]
    dims = {"stem_instance": inst, "stem_prob": np.where(inst > 0, 0.8, 0.2).astype(np.float32)}
    if with_station:
        dims["station"] = station
    laz = _write_las(d / ("merged.laz" if with_station else "nostation.laz"), xyz, **dims)
    g = d / "merged.ground.parquet"
    write_ground_file(g, ground, xyz[:, 2].astype(np.float32), method="test", params={})
    origins = np.column_stack([plot.scanners_xy, np.full(2, 1.5)])
    sph = [_spherical(d / f"vp{i}.parquet", xyz, origins[i], np.ones(len(xyz), bool))
           for i in range(2)]  # fmt: skip
    return plot, laz, g, sph


def test_write_merged_inventory_measures_each_stem_from_its_viewpoints(tmp_path) -> None:
    plot, laz, ground, sph = _merged_inventory_files(tmp_path)
    summary = write_merged_inventory(laz, ground, sph, tmp_path / "m.csv", tmp_path / "m.gpkg")
    assert summary["stations"] == 2 and summary["rows"] == 6 == summary["with_dbh"]
    assert summary["trees_seen_by_several"] == 6 and summary["n_ground_points"] == 4000
    assert (tmp_path / "m.gpkg").exists()
    import pandas as pd

    table = pd.read_csv(tmp_path / "m.csv")
    e = errors(table, plot)
    assert e["share"] == 1.0 and e["dbh_rmse_cm"] < 0.5 and e["position_rmse_cm"] < 0.5
    las = laspy.read(str(laz))
    stem = np.asarray(las.stem_instance) > 0
    xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])
    direct = tree_inventory(
        xyz[stem], xyz[stem, 2], np.asarray(las.stem_instance)[stem],
        np.asarray(las.stem_prob)[stem], ground_xyz=xyz[~stem],
        stations=np.asarray(las.station)[stem], scanners_xy=plot.scanners_xy,
    )  # fmt: skip
    np.testing.assert_allclose(table["dbh_m"], direct["dbh_m"], atol=1e-4)


def test_write_merged_inventory_refuses_files_that_disagree(tmp_path) -> None:
    _, laz, ground, sph = _merged_inventory_files(tmp_path)
    out = tmp_path / "x.csv"
    with pytest.raises(FormatError, match=r"has station 1, but 1 viewpoints' spherical"):
        write_merged_inventory(laz, ground, sph[:1], out)
    (tmp_path / "b").mkdir()
    _, nostation, *_ = _merged_inventory_files(tmp_path / "b", with_station=False)
    with pytest.raises(FormatError, match="labelled merged cloud has no station dimension"):
        write_merged_inventory(nostation, ground, sph, out)
    other = _spherical(tmp_path / "other.parquet", np.zeros((5, 3)), np.zeros(3),
                       np.ones(5, bool))  # fmt: skip
    with pytest.raises(FormatError, match=r"other\.parquet 5; they are not of the same scan"):
        write_merged_inventory(laz, ground, [sph[0], other], out)
    with pytest.raises(ValueError, match="one per viewpoint"):
        write_merged_inventory(laz, ground, [], out)
    assert not out.exists()
