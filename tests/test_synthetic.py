"""Tests of the procedural forest scene, the simulated TLS and the synthetic photos."""

from __future__ import annotations

import csv

import laspy
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from cubeseg.errors import ConfigError
from cubeseg.synthetic import (
    SCAN_FIELDS,
    SPECIES,
    make_scene,
    scan_synthetic,
    write_synthetic_photos,
    write_synthetic_scan,
)

COARSE = 1.0  # deg: 360 x 100 rays, a fraction of a second


@pytest.fixture(scope="module")
def scan05():
    """A 0.5 deg scan of seed 11 (144,000 rays)."""
    return scan_synthetic(seed=11, angular_step_deg=0.5, threads=2)


def _read(path):
    las = laspy.read(path)
    return las, {
        "X": np.asarray(las.X),
        "Y": np.asarray(las.Y),
        "Z": np.asarray(las.Z),
        "intensity": np.asarray(las.intensity),
        "red": np.asarray(las.red),
        "green": np.asarray(las.green),
        "blue": np.asarray(las.blue),
        "classification": np.asarray(las.classification),
        "gps_time": np.asarray(las.gps_time),
        "gt_label": np.asarray(las.gt_label),
        "tree_id": np.asarray(las.tree_id),
    }


def test_laz_is_deterministic_and_valid(tmp_path):
    a = tmp_path / "a.laz"
    b = tmp_path / "b.laz"
    sa = write_synthetic_scan(a, seed=5, angular_step_deg=COARSE)
    sb = write_synthetic_scan(b, seed=5, angular_step_deg=COARSE, threads=2, chunk_rays=3000)
    las, pa = _read(a)
    _, pb = _read(b)
    for k in pa:
        np.testing.assert_array_equal(pa[k], pb[k], err_msg=k)
    assert sa["n_points"] == sb["n_points"] == len(las.points) > 10_000
    assert str(las.header.version) == "1.4"
    assert las.header.point_format.id == 7
    np.testing.assert_allclose(las.header.scales, [0.001, 0.001, 0.001])
    dims = {d.name: d.dtype for d in las.point_format.extra_dimensions}
    assert dims["gt_label"] == np.uint8
    assert dims["tree_id"] == np.int32
    assert las.red.dtype == np.uint16
    # 16-bit colour really uses the 16-bit range (not 8-bit values stored in 16 bits).
    assert las.red.max() > 255
    assert set(np.unique(las.classification)) <= {2, 3, 5, 64}
    assert {2, 5} <= set(np.unique(las.classification))
    # No leftover temporary files next to the output.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.laz", "b.laz"]


def test_different_seeds_differ():
    a = scan_synthetic(seed=1, angular_step_deg=COARSE)
    b = scan_synthetic(seed=2, angular_step_deg=COARSE)
    assert a["x"].size != b["x"].size or not np.array_equal(a["x"], b["x"])
    sa, sb = make_scene(1), make_scene(2)
    assert not np.array_equal(sa.tree_xy[:5], sb.tree_xy[:5])


def test_in_memory_scan_matches_laz(tmp_path):
    out = tmp_path / "s.laz"
    write_synthetic_scan(out, seed=4, angular_step_deg=COARSE)
    mem = scan_synthetic(seed=4, angular_step_deg=COARSE)
    las = laspy.read(out)
    assert set(SCAN_FIELDS) <= set(mem)
    for k, dt in SCAN_FIELDS.items():
        assert mem[k].dtype == dt, k
    np.testing.assert_allclose(np.asarray(las.x), mem["x"], atol=0.0006)
    np.testing.assert_array_equal(np.asarray(las.tree_id), mem["tree_id"])
    np.testing.assert_array_equal(np.asarray(las.red), mem["red"])


def test_ground_truth_consistency(scan05):
    s = scan05
    stem = s["gt_label"] == 1
    assert stem.sum() > 1000
    assert np.all(s["tree_id"][stem] > 0)
    assert np.all(s["classification"][stem] == 5)
    # tree_id > 0 exactly for stems and crowns (class 5).
    np.testing.assert_array_equal(s["tree_id"] > 0, s["classification"] == 5)
    assert np.all(s["gt_label"][s["classification"] != 5] == 0)
    assert np.all(s["tree_id"][s["classification"] == 64] == 0)
    # Crowns: class 5 points that are not stems exist (they occlude the stems).
    assert np.count_nonzero((s["classification"] == 5) & ~stem) > stem.sum() * 0.5


def test_geometry_ranges_fov_and_coverage(scan05):
    s = scan05
    r = np.sqrt(s["x"] ** 2 + s["y"] ** 2 + s["z"] ** 2)
    assert r.max() < 100.0
    assert r.min() > 0.5  # the tripod stands 1.5 m above the ground
    el = np.degrees(np.arcsin(s["z"] / r))
    assert el.min() >= -40.0 - 1e-6 and el.max() <= 60.0 + 1e-6
    az = np.degrees(np.arctan2(s["y"], s["x"])) % 360
    hist, _ = np.histogram(az, bins=72, range=(0, 360))
    assert np.all(hist > 0)
    assert np.all(np.diff(s["gps_time"]) > 0)
    # Ground just below the scanner: steep downward rays hit it at about 1.5 m height.
    down = el < -35
    assert np.median(s["z"][down & (s["classification"] == 2)]) == pytest.approx(-1.5, abs=0.5)


def test_max_range_drops_far_returns():
    s = scan_synthetic(seed=3, angular_step_deg=COARSE, max_range_m=12.0)
    r = np.sqrt(s["x"] ** 2 + s["y"] ** 2 + s["z"] ** 2)
    assert r.max() < 12.0
    full = scan_synthetic(seed=3, angular_step_deg=COARSE)
    assert full["x"].size > s["x"].size


def _bare_plot(seed: int, vertical_fov_deg: tuple[float, float], **kw):
    """A coarse scan of a flat plot with nothing on it."""
    return scan_synthetic(
        seed=seed,
        angular_step_deg=COARSE,
        tree_density_per_ha=0,
        shrub_density_per_ha=0,
        n_poles=0,
        slope_deg=0,
        terrain_noise_m=0,
        vertical_fov_deg=vertical_fov_deg,
        **kw,
    )


def test_no_sky_returns():
    """A flat empty plot scanned above the horizon gives no point at all."""
    s = _bare_plot(0, (5, 60))
    assert s["x"].size == 0
    assert s["summary"]["n_points"] == 0


def test_range_noise_is_gaussian_like():
    """Ground points of a flat bare plot scatter around the plane by about range_noise_m."""
    quiet = _bare_plot(2, (-40, -20), range_noise_m=0.0)
    noisy = _bare_plot(2, (-40, -20), range_noise_m=0.05)
    np.testing.assert_allclose(quiet["z"], -1.5, atol=1e-6)
    r = np.sqrt(noisy["x"] ** 2 + noisy["y"] ** 2 + noisy["z"] ** 2)
    r0 = np.sqrt(quiet["x"] ** 2 + quiet["y"] ** 2 + quiet["z"] ** 2)
    assert np.std(r - r0) == pytest.approx(0.05, rel=0.1)


def test_trees_within_15m_roughly_thirty():
    counts = []
    for seed in range(6):
        sc = make_scene(seed)
        bh = sc.tree_breast_height_xyz()
        counts.append(int(np.sum(np.hypot(bh[:, 0], bh[:, 1]) <= 15.0)))
    assert 20 <= np.mean(counts) <= 40, counts


def test_most_nearby_stems_are_seen(scan05):
    """Crowns and shrubs occlude, but most stems within 15 m leave stem points."""
    s = scan05
    d = np.hypot(s["x"], s["y"])
    seen = np.unique(s["tree_id"][(s["gt_label"] == 1) & (d < 15)])
    n_near = s["summary"]["n_trees_within_15m"]
    assert len(seen) >= 0.6 * n_near


@settings(max_examples=15, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    dbh=st.tuples(st.floats(5, 40), st.floats(0, 30)),
    h=st.tuples(st.floats(5, 20), st.floats(0, 15)),
    lean=st.floats(0, 30),
)
def test_scene_respects_settings(seed, dbh, h, lean):
    dbh_range = (dbh[0], dbh[0] + dbh[1])
    h_range = (h[0], h[0] + h[1])
    sc = make_scene(
        seed, plot_radius_m=20.0, dbh_range_cm=dbh_range, height_range_m=h_range, max_lean_deg=lean
    )
    assert np.all(np.hypot(sc.tree_xy[:, 0], sc.tree_xy[:, 1]) <= 20.0 + 1e-9)
    assert np.all(sc.tree_dbh_m * 100 >= dbh_range[0] - 1e-9)
    assert np.all(sc.tree_dbh_m * 100 <= dbh_range[1] + 1e-9)
    assert np.all(sc.tree_height_m >= min(h_range[0], 3.0) - 1e-9)
    assert np.all(sc.tree_height_m <= max(h_range[1], 3.0) + 1e-9)
    assert np.all(sc.tree_lean_deg <= lean + 1e-9)
    assert set(np.unique(sc.tree_species)) <= set(range(len(SPECIES)))
    # Same seed, same scene.
    again = make_scene(
        seed, plot_radius_m=20.0, dbh_range_cm=dbh_range, height_range_m=h_range, max_lean_deg=lean
    )
    np.testing.assert_array_equal(sc.tree_xy, again.tree_xy)


def _hist_intersection(a: np.ndarray, b: np.ndarray, bins: int = 8) -> float:
    edges = [np.linspace(0, 65536, bins + 1)] * 3
    ha, _ = np.histogramdd(a, bins=edges)
    hb, _ = np.histogramdd(b, bins=edges)
    return float(np.minimum(ha / ha.sum(), hb / hb.sum()).sum())


def test_colour_alone_does_not_separate_stems(scan05):
    s = scan05
    rgb = np.column_stack([s["red"], s["green"], s["blue"]]).astype(np.float64)
    stem = s["gt_label"] == 1
    ground = s["classification"] == 2
    other = ~stem
    # Stem and ground colour distributions overlap substantially.
    assert _hist_intersection(rgb[stem], rgb[ground]) > 0.3
    # A colour-only nearest-centroid rule in RGB misses many stems or takes many non-stems.
    cs, co = rgb[stem].mean(0), rgb[other].mean(0)
    pred = np.linalg.norm(rgb - cs, axis=1) < np.linalg.norm(rgb - co, axis=1)
    tp = np.sum(pred & stem)
    precision = tp / max(pred.sum(), 1)
    recall = tp / stem.sum()
    assert 2 * precision * recall / max(precision + recall, 1e-9) < 0.7


def test_bad_settings_raise_config_error(tmp_path):
    with pytest.raises(ConfigError, match="angular_step_deg"):
        scan_synthetic(seed=1, angular_step_deg=0)
    with pytest.raises(ConfigError, match="vertical_fov_deg"):
        scan_synthetic(seed=1, vertical_fov_deg=(60, -40))
    with pytest.raises(ConfigError, match="dbh_range_cm"):
        make_scene(1, dbh_range_cm=(60, 10))
    with pytest.raises(ConfigError, match="seed"):
        make_scene(-1)
    with pytest.raises(ConfigError, match="fov_deg"):
        write_synthetic_photos(tmp_path / "p", seed=1, count=1, fov_deg=(70, 50))
    assert not (tmp_path / "p").exists()


def test_photos_shapes_masks_and_csv(tmp_path):
    out = tmp_path / "photos"
    summary = write_synthetic_photos(out, seed=2000, count=4, width=96, height=72, threads=2)
    assert summary["count"] == 4
    images = sorted((out / "images").iterdir())
    masks = sorted((out / "masks").iterdir())
    assert [p.name for p in images] == ["000.png", "001.png", "002.png", "003.png"]
    assert [p.name for p in masks] == [p.name for p in images]
    fractions = []
    for ip, mp in zip(images, masks, strict=True):
        im = Image.open(ip)
        mk = Image.open(mp)
        assert im.mode == "RGB" and mk.mode == "L"
        assert im.size == mk.size == (96, 72)
        m = np.asarray(mk)
        assert set(np.unique(m)) <= {0, 255}
        fractions.append(np.mean(m > 0))
        a = np.asarray(im)
        assert a.dtype == np.uint8 and a.std() > 5
    assert sum(0.02 < f < 0.8 for f in fractions) >= 3, fractions
    with open(out / "photos.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["stem"] for r in rows] == ["000", "001", "002", "003"]
    assert [int(r["seed"]) for r in rows] == [2000, 2001, 2002, 2003]
    for r in rows:
        assert 50 <= float(r["fov_deg"]) <= 70
        assert abs(float(r["pitch_deg"])) <= 10
        assert 1.5 <= float(r["eye_height_m"]) <= 1.8
    # Deterministic: same seed, same pixels.
    again = tmp_path / "again"
    write_synthetic_photos(again, seed=2000, count=1, width=96, height=72)
    np.testing.assert_array_equal(
        np.asarray(Image.open(again / "images" / "000.png")), np.asarray(Image.open(images[0]))
    )


def test_photo_sky_is_bright(tmp_path):
    out = tmp_path / "p"
    write_synthetic_photos(out, seed=77, count=1, width=64, height=48, max_pitch_deg=0)
    a = np.asarray(Image.open(out / "images" / "000.png")).astype(int)
    m = np.asarray(Image.open(out / "masks" / "000.png"))
    # The brightest pixels are sky (never stem).
    bright = a.sum(axis=2) > 600
    assert not np.any(m[bright])


@pytest.mark.slow
def test_default_scan_stream(tmp_path):
    out = tmp_path / "default.laz"
    summary = write_synthetic_scan(out, seed=1, threads=2)
    assert summary["n_rays"] == 3600 * 1000
    with laspy.open(out) as fh:
        assert fh.header.point_count == summary["n_points"]


def test_ground_truth_table_matches_stem_points(scan05):
    """Stem points of a tree lie around the tree's axis given by scan_ground_truth."""
    from cubeseg.synthetic import scan_ground_truth

    gt = scan_ground_truth(seed=11, angular_step_deg=0.5)
    s = scan05
    near = np.nonzero(gt["distance_m"] < 12)[0]
    assert near.size > 5
    checked = 0
    for i in near:
        tid = gt["tree_id"][i]
        m = (s["tree_id"] == tid) & (s["gt_label"] == 1) & (np.abs(s["z"] - gt["z"][i]) < 0.3)
        if m.sum() < 5:
            continue
        d = np.hypot(s["x"][m] - gt["x"][i], s["y"][m] - gt["y"][i])
        assert np.median(d) == pytest.approx(gt["dbh_m"][i] / 2, abs=0.03)
        checked += 1
    assert checked >= 3
    assert s["summary"]["n_trees_within_15m"] == int(np.sum(gt["distance_m"] <= 15))


# ----------------------------------------------------------------------------- the forest goes on
def _band_return_share(s: dict, step: float, lo: float = -5.0, hi: float = 3.0) -> float:
    """Share of the scanner's rays with elevations in [lo, hi] that gave a point."""
    from cubeseg.synthetic import scan_geometry

    az, el = scan_geometry(step, (-40, 60))
    r = np.sqrt(s["x"] ** 2 + s["y"] ** 2 + s["z"] ** 2)
    e = np.degrees(np.arcsin(s["z"] / r))
    n_rays = np.count_nonzero((el >= lo) & (el <= hi)) * az.size
    return float(np.count_nonzero((e >= lo) & (e <= hi)) / n_rays)


def test_forest_continues_beyond_the_plot(scan05):
    """Near the horizon almost every ray returns; a forest that ends at the plot does not."""
    full = _band_return_share(scan05, 0.5)
    cut = scan_synthetic(seed=11, angular_step_deg=0.5, outer_radius_m=40.0, camera_shots=0)
    assert full >= 0.9, full
    assert _band_return_share(cut, 0.5) < full - 0.1
    # The ring's trees are real trees with ground truth, beyond the plot.
    trees = scan05["trees"]
    ring = ~trees["in_plot"]
    assert ring.sum() > 2 * trees["in_plot"].sum()
    seen_far = np.unique(
        scan05["tree_id"][(scan05["gt_label"] == 1) & (np.hypot(scan05["x"], scan05["y"]) > 45)]
    )
    assert seen_far.size > 20


def test_outer_ring_does_not_move_the_plot():
    inner = make_scene(3)
    both = make_scene(3, outer_radius_m=90.0)
    n = inner.n_trees
    assert both.n_trees > 3 * n
    np.testing.assert_array_equal(both.tree_xy[:n], inner.tree_xy)
    np.testing.assert_array_equal(both.tree_dbh_m[:n], inner.tree_dbh_m)
    np.testing.assert_array_equal(both.pole_xy, inner.pole_xy)
    d_ring = np.hypot(both.tree_xy[n:, 0], both.tree_xy[n:, 1])
    assert d_ring.min() >= 40.0 - 1e-9 and d_ring.max() <= 90.0 + 1e-9
    with pytest.raises(ConfigError, match="outer_radius_m"):
        make_scene(3, outer_radius_m=20.0)


# ----------------------------------------------------------------------------- the scanner's camera
def test_camera_changes_colour_not_geometry():
    cam = scan_synthetic(seed=6, angular_step_deg=COARSE)
    true = scan_synthetic(seed=6, angular_step_deg=COARSE, camera_shots=0)
    for k in ("x", "y", "z", "gt_label", "tree_id", "classification", "intensity"):
        np.testing.assert_array_equal(cam[k], true[k], err_msg=k)
    assert not np.array_equal(cam["red"], true["red"])
    assert cam["summary"]["camera_images"] == 8
    assert true["summary"]["camera_shots"] == 0


def test_each_shot_has_its_own_exposure_and_seams_show():
    """Per shot, camera colour / true colour differs: the colour jumps where shots meet."""
    from cubeseg.synthetic.tlscamera import CAMERA_DEFAULTS, ScannerCamera, shot_index

    kw = dict(seed=8, angular_step_deg=0.5, camera_vignetting=0.0, camera_misregistration_deg=0.0)
    cam = scan_synthetic(camera_exposure_ev=(-1.0, 1.0), **kw)
    true = scan_synthetic(camera_shots=0, **kw)
    lum_c = cam["red"] + cam["green"].astype(np.float64) + cam["blue"]
    lum_t = true["red"] + true["green"].astype(np.float64) + true["blue"]
    r = np.sqrt(cam["x"] ** 2 + cam["y"] ** 2 + cam["z"] ** 2)
    az = np.degrees(np.arctan2(cam["y"], cam["x"])) % 360
    el = np.degrees(np.arcsin(cam["z"] / r))
    shot = shot_index(ScannerCamera.from_settings(CAMERA_DEFAULTS), (-40, 60), az, el)
    ok = lum_t > 3000
    ratio = [np.median(lum_c[ok & (shot == k)] / lum_t[ok & (shot == k)]) for k in range(8)]
    assert np.std(np.log(ratio)) > 0.15, ratio
    # Ground points within 1 deg either side of a seam: a step in brightness.
    ground = ok & (true["classification"] == 2) & (el < -10)
    steps = []
    for k in range(8):
        seam = (k * 45.0 + 22.5) % 360
        d = (az - seam + 180) % 360 - 180
        left = ground & (d > -1.5) & (d < 0)
        right = ground & (d > 0) & (d < 1.5)
        steps.append(
            abs(
                np.log(
                    np.median(lum_c[left] / lum_t[left]) / np.median(lum_c[right] / lum_t[right])
                )
            )
        )
    assert np.median(steps) > 0.1, steps


def test_camera_offset_and_misregistration_miscolour_depth_edges():
    """A camera beside the laser paints the background next to near stems with their
    colour (parallax); a misregistered shot also gives stem edges background colours."""
    from cubeseg.synthetic.tlscamera import tone_map

    neutral = dict(
        seed=9,
        angular_step_deg=0.25,
        camera_exposure_ev=(0, 0),
        camera_white_balance=(1, 1),
        camera_gamma=(1, 1),
        camera_saturation=(1, 1),
        camera_vignetting=0.0,
        threads=2,
    )
    true = scan_synthetic(camera_shots=0, **neutral)
    rgb = np.column_stack([true["red"], true["green"], true["blue"]]) / 65535
    expect = 255 * tone_map(rgb, 1, 1)
    near = np.hypot(true["x"], true["y"]) < 15
    stem = near & (true["gt_label"] == 1)

    def miscoloured(offset, misregistration):
        s = scan_synthetic(
            camera_offset_m=offset, camera_misregistration_deg=misregistration, **neutral
        )
        got = np.column_stack([s["red"], s["green"], s["blue"]]) / 257.0
        wrong = np.abs(got - expect).max(axis=1) > 40
        return float(np.mean(wrong[near])), float(np.mean(wrong[stem]))

    centred = miscoloured((0.0, 0.0, 0.0), 0.0)
    beside = miscoloured((0.0, 0.25, 0.1), 0.0)
    turned = miscoloured((0.0, 0.0, 0.0), 0.5)
    assert beside[0] > 1.25 * centred[0], (centred, beside)
    assert turned[1] > 2.5 * centred[1], (centred, turned)


def test_camera_settings_are_checked():
    with pytest.raises(ConfigError, match="camera_shots"):
        scan_synthetic(seed=1, angular_step_deg=2, camera_shots=2)
    with pytest.raises(ConfigError, match="camera_offset_m"):
        scan_synthetic(seed=1, angular_step_deg=2, camera_offset_m=(0, 0))
    with pytest.raises(ConfigError, match="camera_gamma"):
        scan_synthetic(seed=1, angular_step_deg=2, camera_gamma=(1.5, 0.5))
    with pytest.raises(ConfigError, match="unknown synthetic scan setting"):
        scan_synthetic(seed=1, angular_step_deg=2, camera_iso=100)


def test_wide_fov_uses_rows_of_shots():
    s = scan_synthetic(seed=4, angular_step_deg=2.0, vertical_fov_deg=(-90, 90))
    assert s["summary"]["camera_images"] == 16
    assert s["x"].size > 0


# ----------------------------------------------------------------------------- per-tree truth
def test_tree_table_matches_the_stem_points(tmp_path):
    """Stem points at 1.3 m above the ground lie at DBH / 2 from the tree's axis."""
    laz, trees_csv = tmp_path / "s.laz", tmp_path / "s.trees.csv"
    summary = write_synthetic_scan(
        laz, seed=12, angular_step_deg=0.2, range_noise_m=0.0, trees_path=trees_csv, threads=2
    )
    with open(trees_csv) as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == [
        "tree_id", "base_x", "base_y", "base_z", "x", "y", "z", "dbh_m", "height_m",
        "lean_deg", "lean_azimuth_deg", "species", "crown_base_m", "distance_m", "in_plot",
        "n_stem_points",
    ]  # fmt: skip
    assert len(rows) == summary["n_trees"]
    las = laspy.read(laz)
    x, y, z = (np.asarray(v) for v in (las.x, las.y, las.z))
    stem = np.asarray(las.gt_label) == 1
    tid = np.asarray(las.tree_id)
    assert sum(int(r["n_stem_points"]) for r in rows) == stem.sum()
    checked = 0
    for r in rows:
        if float(r["distance_m"]) > 12:
            continue
        assert r["species"] in SPECIES
        base = np.array([float(r["base_x"]), float(r["base_y"]), float(r["base_z"])])
        bh = np.array([float(r["x"]), float(r["y"]), float(r["z"])])
        assert bh[2] - base[2] == pytest.approx(1.3, abs=1e-3)
        lean, lean_az = np.radians(float(r["lean_deg"])), np.radians(float(r["lean_azimuth_deg"]))
        axis = np.array(
            [np.sin(lean) * np.cos(lean_az), np.sin(lean) * np.sin(lean_az), np.cos(lean)]
        )
        np.testing.assert_allclose((bh - base) / np.linalg.norm(bh - base), axis, atol=1e-3)
        m = stem & (tid == int(r["tree_id"])) & (np.abs(z - bh[2]) < 0.05)
        if m.sum() < 5:
            continue
        q = np.column_stack([x[m], y[m], z[m]]) - bh
        dist = np.linalg.norm(q - np.outer(q @ axis, axis), axis=1)
        # Exact up to the 1 mm LAS scale and the taper over +-5 cm of height.
        np.testing.assert_allclose(dist, float(r["dbh_m"]) / 2, atol=0.004)
        checked += 1
    assert checked >= 5


def test_photos_have_their_own_exposure(tmp_path):
    out = tmp_path / "p"
    write_synthetic_photos(out, seed=3000, count=3, width=64, height=48, exposure_ev=(-1, 1))
    with open(out / "photos.csv") as fh:
        ev = [float(r["exposure_ev"]) for r in csv.DictReader(fh)]
    assert all(-1 <= e <= 1 for e in ev) and len(set(ev)) == 3
    with pytest.raises(ConfigError, match="exposure_ev"):
        write_synthetic_photos(tmp_path / "q", seed=1, count=1, exposure_ev=(1, -1))


# ----------------------------------------------------------------------------- the settings
def test_settings_defaults_are_the_config_schemas(repo_root):
    """SceneSettings, ScanSettings, ScannerCamera and PhotoSettings hold the schema's keys
    and defaults: the config, the library and the workflow script share them."""
    import dataclasses

    import yaml

    from cubeseg.synthetic import PhotoSettings
    from cubeseg.synthetic.scanner import SCAN_DEFAULTS

    schema = yaml.safe_load((repo_root / "workflow/schemas/config.schema.yaml").read_text())
    defs = schema["$defs"]

    def plain(v):
        return list(v) if isinstance(v, tuple) else v

    scan = {k: v["default"] for k, v in defs["synthetic_scan"]["properties"].items() if k != "seed"}
    assert list(SCAN_DEFAULTS) == list(scan)
    assert {k: plain(v) for k, v in SCAN_DEFAULTS.items()} == scan
    photos = {f.name: plain(f.default) for f in dataclasses.fields(PhotoSettings)}
    photos.pop("seed")
    assert photos == {
        k: v["default"] for k, v in defs["synthetic_photos"]["properties"].items() if k != "seed"
    }


def test_scan_settings_from_config_and_keywords_agree():
    from cubeseg.synthetic import ScanSettings

    entry = {"seed": 3, "angular_step_deg": 2, "plot_radius_m": 25, "camera_shots": 4}
    s = ScanSettings.from_config(entry)
    assert s.angular_step_deg == 2.0 and s.scene.plot_radius_m == 25.0 and s.camera.shots == 4
    # The forest reaches as far as the scanner sees unless told otherwise.
    assert s.scene.outer_radius_m == 100.0
    assert ScanSettings.from_config({**entry, "outer_radius_m": 30}).scene.outer_radius_m == 30.0
    by_object = scan_synthetic(s)
    by_keywords = scan_synthetic(**entry)
    for k in SCAN_FIELDS:
        np.testing.assert_array_equal(by_object[k], by_keywords[k], err_msg=k)
    with pytest.raises(TypeError, match="not both"):
        scan_synthetic(s, seed=4)
    with pytest.raises(ConfigError, match="unknown synthetic scan setting.*plot_radius"):
        ScanSettings.from_config({"seed": 1, "plot_radius": 20})
    with pytest.raises(ConfigError, match="seed is missing"):
        ScanSettings.from_config({"angular_step_deg": 1})
    with pytest.raises(ConfigError, match="scanner_height_m"):
        ScanSettings.from_config({"seed": 1, "scanner_height_m": 0})
    with pytest.raises(ConfigError, match="range_noise_m"):
        ScanSettings(seed=1, range_noise_m=-0.1)


def test_scene_settings_are_checked_and_normalised():
    from cubeseg.synthetic import SceneSettings

    s = SceneSettings(dbh_range_cm=[12, 40], n_poles=2.0, plot_radius_m=20)
    assert s.dbh_range_cm == (12.0, 40.0) and s.n_poles == 2 and s.plot_radius_m == 20.0
    assert s.outer_radius_m is None and s.forest_radius_m == 20.0
    np.testing.assert_array_equal(
        make_scene(5, s).tree_xy,
        make_scene(5, dbh_range_cm=(12, 40), n_poles=2, plot_radius_m=20).tree_xy,
    )
    assert make_scene(5, s, plot_radius_m=15).settings.plot_radius_m == 15.0
    for bad, key in (
        (dict(plot_radius_m=0), "plot_radius_m"),
        (dict(max_lean_deg=31), "max_lean_deg"),
        (dict(slope_deg=-1), "slope_deg"),
        (dict(tree_density_per_ha=-1), "tree_density_per_ha"),
        (dict(height_range_m="tall"), r"height_range_m='tall': expected two numbers"),
    ):
        with pytest.raises(ConfigError, match=key):
            SceneSettings(**bad)


def test_photo_settings_are_checked(tmp_path):
    from cubeseg.synthetic import PhotoSettings

    assert PhotoSettings(seed=1, fov_deg=[40, 60]).fov_deg == (40.0, 60.0)
    for bad, key in (
        (dict(seed=-1), "seed"),
        (dict(seed=1, count=0), "count"),
        (dict(seed=1, width=16), "width"),
        (dict(seed=1, max_pitch_deg=50), "max_pitch_deg"),
        (dict(seed=1, fov_deg="wide"), "fov_deg"),
    ):
        with pytest.raises(ConfigError, match=key):
            PhotoSettings(**bad)
    with pytest.raises(ConfigError, match="count"):
        write_synthetic_photos(tmp_path / "p", PhotoSettings(seed=1, count=2), count=0)
    assert not (tmp_path / "p").exists()


def _to_scene(xy: np.ndarray, summary: dict) -> np.ndarray:
    """Scanner-frame (x, y) of a scan -> the scene frame, by the summary's pose."""
    h = np.radians(summary["heading_deg"])
    rot = np.array([[np.cos(h), -np.sin(h)], [np.sin(h), np.cos(h)]])
    return xy @ rot.T + np.asarray(summary["scanner_origin_scene"][:2])


def test_stations_of_one_seed_see_one_forest():
    """Two stations of one seed: one scene, each scan in its own frame, the pose given."""
    centre = scan_synthetic(seed=3, angular_step_deg=COARSE)
    trees = centre["trees"]
    # a clear spot 8 m from the centre, away from every stem
    station = next(
        (float(x), float(y))
        for x, y in ((8, 0), (0, 8), (-8, 0), (0, -8), (6, 6))
        if np.min(np.hypot(*(_to_scene(np.c_[trees["base_x"], trees["base_y"]], centre["summary"]) - (x, y)).T)) > 2.0
    )  # fmt: skip
    other = scan_synthetic(seed=3, angular_step_deg=COARSE, station_xy_m=station)
    origin = other["summary"]["scanner_origin_scene"]
    assert origin[:2] == pytest.approx(list(station))
    assert other["summary"]["heading_deg"] == centre["summary"]["heading_deg"]
    # the same trees, at the same scene positions, at other distances
    a, b = centre["trees"], other["trees"]
    np.testing.assert_array_equal(a["tree_id"], b["tree_id"])
    pa = _to_scene(np.c_[a["base_x"], a["base_y"]], centre["summary"])
    pb = _to_scene(np.c_[b["base_x"], b["base_y"]], other["summary"])
    np.testing.assert_allclose(pa, pb, atol=1e-9)
    breast = _to_scene(np.c_[b["x"], b["y"]], other["summary"])
    np.testing.assert_allclose(b["distance_m"], np.hypot(*(breast - station).T), atol=1e-6)
    # a tree's stem points from both stations lie on the same stem in the scene frame
    seen = [t for t in np.unique(centre["tree_id"][centre["gt_label"] == 1]) if t > 0]
    both = [t for t in seen if np.sum((other["tree_id"] == t) & (other["gt_label"] == 1)) > 20]
    t = both[0]
    ma = (centre["tree_id"] == t) & (centre["gt_label"] == 1) & (np.abs(centre["z"]) < 3)
    mb = (other["tree_id"] == t) & (other["gt_label"] == 1) & (np.abs(other["z"]) < 3)
    ca = _to_scene(np.c_[centre["x"][ma], centre["y"][ma]], centre["summary"]).mean(axis=0)
    cb = _to_scene(np.c_[other["x"][mb], other["y"][mb]], other["summary"]).mean(axis=0)
    i = int(np.flatnonzero(a["tree_id"] == t)[0])
    assert np.hypot(*(ca - cb)) < a["dbh_m"][i] + 0.05  # the near sides of one stem


def test_a_station_must_stand_on_free_ground_in_the_plot():
    s = scan_synthetic(seed=3, angular_step_deg=COARSE)
    trees = s["trees"]
    i = int(np.argmin(trees["distance_m"]))
    stem = _to_scene(np.c_[trees["base_x"][i : i + 1], trees["base_y"][i : i + 1]], s["summary"])
    with pytest.raises(ConfigError, match=r"station_xy_m.*stem of tree .*move the station"):
        scan_synthetic(seed=3, angular_step_deg=COARSE, station_xy_m=stem[0].tolist())
    with pytest.raises(ConfigError, match=r"station_xy_m.*within plot_radius_m"):
        scan_synthetic(seed=3, angular_step_deg=COARSE, station_xy_m=[100.0, 0.0])
    with pytest.raises(ConfigError, match="station_xy_m"):
        scan_synthetic(seed=3, angular_step_deg=COARSE, station_xy_m="centre")
