"""Several synthetic stations of one plot: the plot frame, the simulated registration error
and the station pose file."""

from __future__ import annotations

import csv
import dataclasses
import json

import laspy
import numpy as np
import pytest

from cubeseg.errors import ConfigError, FormatError
from cubeseg.io.pose import StationPose, read_station_pose, write_station_pose
from cubeseg.synthetic import ScanSettings, scan_ground_truth, write_synthetic_scan
from cubeseg.synthetic.registration import register_station, rotation_xyz

# A small plot (15 m, the forest to 30 m), no camera, no range noise: about 0.5 s a scan
# at 1 deg. Seed 3 has free ground at both stations.
SMALL = dict(
    seed=3, angular_step_deg=1.0, plot_radius_m=15, max_range_m=30, camera_shots=0,
    range_noise_m=0.0,
)  # fmt: skip
STATIONS = ((0.0, 0.0), (6.0, 4.0))
EXACT = dict(registration_sigma_m=0.0, registration_sigma_deg=0.0)


def _scan(tmp_path, name: str, **settings) -> tuple[np.ndarray, laspy.LasData, dict, list]:
    """Write a scan (LAZ, tree table, pose); return its xyz, LAS, pose file and tree rows."""
    laz, trees, pose = (tmp_path / f"{name}{ext}" for ext in (".laz", ".trees.csv", ".pose.json"))
    write_synthetic_scan(laz, **{**SMALL, **settings}, trees_path=trees, pose_path=pose)
    las = laspy.read(laz)
    with open(trees) as fh:
        rows = list(csv.DictReader(fh))
    xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])
    return xyz, las, json.loads(pose.read_text()), rows


def _yaw(deg: float) -> np.ndarray:
    return rotation_xyz([0.0, 0.0, deg])


def test_scanner_frame_is_unchanged_and_its_pose_is_the_identity(tmp_path):
    a = write_synthetic_scan(tmp_path / "a.laz", **SMALL, trees_path=tmp_path / "a.csv")
    # frame scanner ignores the registration error's settings
    b = write_synthetic_scan(
        tmp_path / "b.laz", **SMALL, frame="scanner", registration_sigma_m=0.5,
        trees_path=tmp_path / "b.csv", pose_path=tmp_path / "b.pose.json",
    )  # fmt: skip
    assert a["pose_path"] is None and not list(tmp_path.glob("a*.json"))
    for ext in (".laz", ".csv"):
        assert (tmp_path / f"a{ext}").read_bytes() == (tmp_path / f"b{ext}").read_bytes()
    pose = json.loads((tmp_path / "b.pose.json").read_text())
    assert pose == b["pose"] == a["pose"]
    assert pose["frame"] == "scanner"
    assert pose["origin"] == pose["true_origin"] == [0.0, 0.0, 0.0]
    assert pose["yaw_deg"] == pose["true_yaw_deg"] == 0.0
    assert pose["rotation"] == np.eye(3).tolist()
    assert pose["translation_error_m"] == pose["rotation_error_deg"] == [0.0, 0.0, 0.0]
    read = read_station_pose(tmp_path / "b.pose.json")
    assert read.frame == "scanner" and read.yaw_deg == 0.0
    np.testing.assert_array_equal(read.origin, np.zeros(3))
    np.testing.assert_array_equal(read.rotation, np.eye(3))


def _axis_distance(xyz: np.ndarray, row: dict) -> np.ndarray:
    """Horizontal-ish distance of points to a tree's axis (through its base and breast point)."""
    base = np.array([float(row[k]) for k in ("base_x", "base_y", "base_z")])
    bh = np.array([float(row[k]) for k in ("x", "y", "z")])
    axis = (bh - base) / np.linalg.norm(bh - base)
    q = xyz - bh
    return np.linalg.norm(q - np.outer(q @ axis, axis), axis=1)


def test_two_stations_coincide_in_the_plot_frame(tmp_path):
    scans = [
        _scan(tmp_path, f"s{i}", frame="plot", station_xy_m=xy, angular_step_deg=0.5, **EXACT)
        for i, xy in enumerate(STATIONS)
    ]
    (xyz_a, las_a, pose_a, rows_a), (xyz_b, las_b, pose_b, rows_b) = scans
    # one tree table, in the scene frame, whichever station measured it
    for ra, rb in zip(rows_a, rows_b, strict=True):
        assert {**ra, "n_stem_points": 0} == {**rb, "n_stem_points": 0}
    truth = scan_ground_truth(**SMALL, frame="plot")
    i = int(np.flatnonzero(truth["tree_id"] == int(rows_a[0]["tree_id"]))[0])
    assert float(rows_a[0]["base_x"]) == pytest.approx(truth["base_x"][i], abs=1e-4)
    assert float(rows_a[0]["distance_m"]) == pytest.approx(
        np.hypot(truth["x"][i], truth["y"][i]), abs=1e-4
    )
    # each pose: the station where it stands, no error
    for pose, xy in zip((pose_a, pose_b), STATIONS, strict=True):
        assert pose["frame"] == "plot" and pose["origin"] == pose["true_origin"]
        assert pose["origin"][:2] == list(xy)
    # a stem's points from both stations lie on the one true stem of the plot frame
    both = 0
    for row in rows_a:
        band = [
            (np.asarray(las.gt_label) == 1)
            & (np.asarray(las.tree_id) == int(row["tree_id"]))
            & (np.abs(xyz[:, 2] - float(row["z"])) < 0.1)
            for xyz, las in ((xyz_a, las_a), (xyz_b, las_b))
        ]
        if min(m.sum() for m in band) < 5:
            continue
        for xyz, m in zip((xyz_a, xyz_b), band, strict=True):
            np.testing.assert_allclose(
                _axis_distance(xyz[m], row), float(row["dbh_m"]) / 2, atol=0.005
            )
        both += 1
    assert both >= 3


def _undo(xyz: np.ndarray, pose: dict) -> np.ndarray:
    """Registered points -> scanner frame (estimated pose) -> plot frame (true pose)."""
    scanner = (xyz - np.asarray(pose["origin"])) @ np.asarray(pose["rotation"])
    return scanner @ _yaw(pose["true_yaw_deg"]).T + np.asarray(pose["true_origin"])


def test_the_registration_error_is_the_pose_files(tmp_path):
    station = dict(frame="plot", station_xy_m=STATIONS[1])
    exact, _, exact_pose, _ = _scan(tmp_path, "exact", **station, **EXACT)
    sigmas = dict(registration_sigma_m=0.05, registration_sigma_deg=0.5)
    moved, _, pose, _ = _scan(tmp_path, "moved", **station, **sigmas)
    assert pose["true_origin"] == exact_pose["true_origin"]
    assert pose["true_yaw_deg"] == pytest.approx(exact_pose["true_yaw_deg"], abs=1e-9)
    assert (pose["registration_sigma_m"], pose["registration_sigma_deg"]) == (0.05, 0.5)
    # the estimate is the error applied to the truth
    est = rotation_xyz(pose["rotation_error_deg"]) @ _yaw(pose["true_yaw_deg"])
    np.testing.assert_allclose(pose["rotation"], est, atol=1e-12)
    np.testing.assert_allclose(
        pose["origin"], np.add(pose["true_origin"], pose["translation_error_m"]), atol=1e-12
    )
    read = read_station_pose(tmp_path / "moved.pose.json")
    assert read.yaw_deg == pytest.approx(
        pose["true_yaw_deg"] + pose["rotation_error_deg"][2], abs=0.01
    )
    # the points carry the error, and undoing it gives back the exact scan (to the LAS mm)
    assert moved.shape == exact.shape
    assert np.median(np.linalg.norm(moved - exact, axis=1)) > 0.02
    np.testing.assert_allclose(_undo(moved, pose), exact, atol=0.0015)


def test_each_station_draws_its_own_error_the_same_every_time():
    origin = np.array([6.0, 4.0, 1.5])
    one = register_station("plot", 3, origin, 30.0, (0.003, 0.003)).as_dict()
    assert one == register_station("plot", 3, origin, 30.0, (0.003, 0.003)).as_dict()
    other_station = register_station("plot", 3, origin + [0.5, 0, 0], 30.0, (0.003, 0.003))
    other_seed = register_station("plot", 4, origin, 30.0, (0.003, 0.003))
    for other in (other_station.as_dict(), other_seed.as_dict()):
        assert other["translation_error_m"] != one["translation_error_m"]
        assert other["rotation_error_deg"] != one["rotation_error_deg"]
    # the errors' spread is the sigmas
    draws = [
        register_station("plot", 1, np.array([x, 0.0, 0.0]), 0.0, (0.003, 0.01))
        for x in np.linspace(-10, 10, 400)
    ]
    dt = np.array([d.translation_error_m for d in draws])
    angles = np.array([d.rotation_error_deg for d in draws])
    np.testing.assert_allclose(dt.std(axis=0), 0.003, rtol=0.15)
    np.testing.assert_allclose(angles.std(axis=0), 0.01, rtol=0.15)
    assert np.all(np.abs(dt.mean(axis=0)) < 0.0006)


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (dict(frame="world"), r"frame='world': expected one of scanner, plot"),
        (dict(frame=None), "frame=None"),
        (dict(registration_sigma_m=-0.001), r"registration_sigma_m=-0.001: expected a number >= 0"),
        (dict(registration_sigma_m=float("nan")), "registration_sigma_m=nan"),
        (dict(registration_sigma_deg="small"), "registration_sigma_deg='small'"),
        (dict(registration_sigma_deg=True), "registration_sigma_deg=True"),
    ],
)
def test_bad_plot_settings_raise_config_error(bad, match):
    with pytest.raises(ConfigError, match=match):
        ScanSettings.from_config({"seed": 1, **bad})


def test_plot_settings_are_normalised():
    s = ScanSettings.from_config({"seed": 1, "frame": "plot", "registration_sigma_m": 0})
    assert (s.frame, s.registration_sigma_m, s.registration_sigma_deg) == ("plot", 0.0, 0.003)
    assert isinstance(s.registration_sigma_m, float)


def _pose(**changes) -> dict:
    pose = {"frame": "plot", "origin": [1.0, 2.0, 3.0], "yaw_deg": 90.0}
    pose["rotation"] = _yaw(90.0).tolist()
    return {**pose, **changes}


def test_station_pose_round_trip(tmp_path):
    path = tmp_path / "sub" / "s.pose.json"
    write_station_pose(path, _pose(true_yaw_deg=90.0))
    pose = read_station_pose(path)
    assert isinstance(pose, StationPose) and pose.frame == "plot" and pose.yaw_deg == 90.0
    np.testing.assert_array_equal(pose.origin, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(pose.rotation, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    assert sorted(p.name for p in path.parent.iterdir()) == ["s.pose.json"]  # no temporaries
    with pytest.raises(dataclasses.FrozenInstanceError):
        pose.yaw_deg = 0.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("{not json", r"not JSON"),
        ("[1, 2, 3]", r"holds a JSON list, not an object"),
        (json.dumps({"frame": "plot", "origin": [0, 0, 0]}), r"missing key\(s\) yaw_deg, rotation"),
        (json.dumps(_pose(frame="world")), r"frame='world' is none of scanner, plot"),
        (json.dumps(_pose(origin=[1.0, 2.0])), r"origin=\[1.0, 2.0\] is not 3 numbers"),
        (json.dumps(_pose(origin=[1.0, "2", 3.0])), r"origin=.* is not 3 numbers"),
        (json.dumps(_pose(yaw_deg=None)), r"yaw_deg=None is not a number"),
        (json.dumps(_pose(rotation=[[1, 0, 0], [0, 1, 0]])), r"rotation=.* is not 3 rows of 3"),
        (json.dumps(_pose(rotation=(2 * np.eye(3)).tolist())), r"rotation is not a rotation"),
        (json.dumps(_pose(yaw_deg=80.0)), r"yaw_deg=80.0 disagrees with the rotation"),
    ],
)
def test_read_station_pose_errors_name_the_file_and_the_fix(tmp_path, text, match):
    path = tmp_path / "s.pose.json"
    path.write_text(text)
    with pytest.raises(FormatError, match=match) as info:
        read_station_pose(path)
    assert str(path) in str(info.value) and "rerun the synthetic_scan rule" in str(info.value)
