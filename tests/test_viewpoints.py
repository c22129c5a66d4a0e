"""Virtual stations of a merged cloud (cubeseg.projection.viewpoints; docs/plots.md)."""

from __future__ import annotations

import math
from pathlib import Path

import laspy
import numpy as np
import pytest

from cubeseg.errors import ConfigError, FormatError, ViewpointError
from cubeseg.io.pose import read_station_pose
from cubeseg.projection.spherical import SphericalSettings
from cubeseg.projection.viewpoints import choose_viewpoints, write_viewpoints

#: Stems of the test plot: (x, y, radius) in m.
STEMS = [(-4.0, -3.0, 0.25), (3.0, 4.0, 0.2), (5.0, -5.0, 0.3), (-5.0, 5.0, 0.15), (0.5, 0.5, 0.2)]
#: A shrub: x and y ranges (m), 0.3-1.2 m above the ground.
SHRUB = ((1.0, 3.0), (-3.0, -1.0))
SLOPE = 0.1  # the ground rises 10 cm per m of x


def plot_cloud(seed: int = 3) -> np.ndarray:
    """A 16 x 16 m plot on a slope: dense ground, stems, a shrub, canopy points, and a
    sparse fringe of ground beyond x > 8 m."""
    rng = np.random.default_rng(seed)
    ground = rng.uniform(-8, 8, (60_000, 2))
    fringe = np.column_stack([rng.uniform(8, 14, 300), rng.uniform(-8, 8, 300)])
    xy = np.vstack([ground, fringe])
    parts = [np.column_stack([xy, SLOPE * xy[:, 0] + rng.normal(0, 0.02, len(xy))])]
    for x, y, r in STEMS:
        t, z = rng.uniform(0, 2 * math.pi, 4000), rng.uniform(0, 12, 4000)
        parts.append(np.column_stack([x + r * np.cos(t), y + r * np.sin(t), SLOPE * x + z]))
    sx, sy = rng.uniform(*SHRUB[0], 3000), rng.uniform(*SHRUB[1], 3000)
    parts.append(np.column_stack([sx, sy, SLOPE * sx + rng.uniform(0.3, 1.2, 3000)]))
    canopy = rng.uniform(-8, 8, (5000, 2))
    parts.append(np.column_stack([canopy, SLOPE * canopy[:, 0] + rng.uniform(8, 12, 5000)]))
    return np.vstack(parts)


def _clear_of_obstacles(vp: np.ndarray, clearance: float) -> bool:
    """No stem's surface nor the shrub's box within ``clearance`` (less 1 cm: the box's
    edge is where its points end) of ``vp`` horizontally."""
    for x, y, r in STEMS:
        if math.hypot(vp[0] - x, vp[1] - y) - r <= clearance - 0.01:
            return False
    dx = max(SHRUB[0][0] - vp[0], 0, vp[0] - SHRUB[0][1])
    dy = max(SHRUB[1][0] - vp[1], 0, vp[1] - SHRUB[1][1])
    return math.hypot(dx, dy) > clearance - 0.01


@pytest.mark.parametrize("n", [1, 5, 12])
def test_viewpoints_avoid_stems_and_shrubs_and_stand_on_covered_ground(n: int) -> None:
    xyz = plot_cloud()
    vps = choose_viewpoints(xyz, n)
    assert vps.shape == (n, 3) and vps.dtype == np.float64
    assert len({(round(x, 6), round(y, 6)) for x, y, _ in vps}) == n  # one per cell
    for vp in vps:
        assert _clear_of_obstacles(vp, 0.5), vp
        assert -7.5 <= vp[0] <= 7.5 and -7.5 <= vp[1] <= 7.5, vp  # not the fringe, not the edge
        assert vp[2] == pytest.approx(SLOPE * vp[0] + 1.5, abs=0.1)  # 1.5 m above its ground
    assert np.hypot(*vps[0, :2]) < 3.0  # the first one near the centre


def test_viewpoints_spread_over_the_plot() -> None:
    vps = choose_viewpoints(plot_cloud(), 4)
    gaps = [np.min(np.hypot(*(np.delete(vps, i, 0)[:, :2] - vps[i, :2]).T)) for i in range(4)]
    assert min(gaps) > 4.0  # four viewpoints on 16 x 16 m: about 8 m apart, not bunched


def test_viewpoints_are_deterministic_and_a_larger_clearance_keeps_farther_away() -> None:
    xyz = plot_cloud()
    a = choose_viewpoints(xyz, 6)
    np.testing.assert_array_equal(a, choose_viewpoints(xyz.copy(), 6))
    # subsampled: the draw is seeded, so the same again
    b = choose_viewpoints(xyz, 6, max_points=20_000)
    np.testing.assert_array_equal(b, choose_viewpoints(xyz, 6, max_points=20_000))
    for vp in choose_viewpoints(xyz, 6, clearance_m=1.5):
        assert _clear_of_obstacles(vp, 1.5), vp


def test_non_finite_points_are_left_out() -> None:
    xyz = plot_cloud()
    with_nan = np.vstack([xyz, np.full((50, 3), np.nan)])
    np.testing.assert_array_equal(choose_viewpoints(with_nan, 3), choose_viewpoints(xyz, 3))


def test_a_cloud_too_sparse_or_too_cluttered_names_the_counts() -> None:
    with pytest.raises(ViewpointError, match=r"has 4 finite points of 6"):
        choose_viewpoints(np.r_[np.ones((4, 3)), np.full((2, 3), np.nan)], 1)
    xyz = plot_cloud()
    with pytest.raises(ViewpointError, match=r"200 viewpoints asked.* has \d+ free, covered cells"
                       r".*Ask for at most \d+ viewpoints"):  # fmt: skip
        choose_viewpoints(xyz, 200)
    # a stand of stems 0.6 m apart: no cell is 0.5 m clear of them
    rng = np.random.default_rng(0)
    gx, gy = np.meshgrid(np.arange(-3, 3, 0.6), np.arange(-3, 3, 0.6))
    stems = np.column_stack([np.repeat(gx.ravel(), 200), np.repeat(gy.ravel(), 200),
                             np.tile(rng.uniform(0, 3, 200), gx.size)])  # fmt: skip
    floor = np.column_stack([rng.uniform(-3, 3, (20_000, 2)), np.zeros(20_000)])
    with pytest.raises(ViewpointError, match=r"has 0 free, covered cells.*clearance_m=0.5"):
        choose_viewpoints(np.vstack([stems, floor]), 1)


def test_bad_settings_name_the_setting() -> None:
    xyz = plot_cloud()
    with pytest.raises(ConfigError, match="0 viewpoints asked"):
        choose_viewpoints(xyz, 0)
    with pytest.raises(ConfigError, match="cell_m"):
        choose_viewpoints(xyz, 1, cell_m=0)
    with pytest.raises(ConfigError, match="band_m"):
        choose_viewpoints(xyz, 1, band_m=(2.0, 1.0))
    with pytest.raises(ConfigError, match="clearance_m"):
        choose_viewpoints(xyz, 1, clearance_m=-1)


def test_write_viewpoints_writes_poses_the_spherical_step_reads(tmp_path: Path) -> None:
    xyz = plot_cloud()
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.scales, header.offsets = np.full(3, 0.001), np.array([-20.0, -20.0, -5.0])
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz.T
    merged = tmp_path / "merged.laz"
    las.write(str(merged))
    poses = [tmp_path / f"vp{i}.pose.json" for i in range(3)]
    vps = write_viewpoints(merged, poses, clearance_m=0.6)
    read_back = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])
    np.testing.assert_array_equal(vps, choose_viewpoints(read_back, 3, clearance_m=0.6))
    for path, vp in zip(poses, vps, strict=True):
        pose = read_station_pose(path)
        assert pose.frame == "plot" and pose.yaw_deg == 0.0
        np.testing.assert_array_equal(pose.origin, vp)
        np.testing.assert_array_equal(pose.rotation, np.eye(3))
        s = SphericalSettings.from_config({}, pose_file=path)
        assert list(s.origin) == vp.tolist() and s.yaw_deg == 0.0
    with pytest.raises(ConfigError, match="no pose files"):
        write_viewpoints(merged, [])
    header.add_extra_dims([laspy.ExtraBytesParams("Station", np.uint8)])
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz.T
    las.write(str(tmp_path / "station.laz"))
    with pytest.raises(FormatError, match=r"station\.laz: .* dimension 'station'.*copy of the"):
        write_viewpoints(tmp_path / "station.laz", poses)
