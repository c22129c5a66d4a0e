"""Tests of the 3D refinement: which stem instances look like stems."""

from __future__ import annotations

import numpy as np
import pytest

from cubeseg.errors import ConfigError
from cubeseg.pointcloud.refine import RefineSettings, instance_features, refine_stems

# The shape tests alone: these scenes' stems have no crowns, so the open-top test
# (tested below with one) would take them for poles.
SHAPE_ONLY = {"open_top_share": None}


def _cylinder(rng, x, y, z0, z1, r=0.15, n=600, tilt_deg=0.0):
    t = rng.uniform(0, np.pi, n)  # the half a scanner sees
    h = rng.uniform(0, z1 - z0, n)
    a = np.radians(tilt_deg)
    return np.column_stack(
        [x + r * np.cos(t) + h * np.sin(a), y + r * np.sin(t), z0 + h * np.cos(a)]
    )


@pytest.fixture
def scene():
    rng = np.random.default_rng(3)
    parts = {
        "stem": _cylinder(rng, 5, 0, 0.0, 6.0),
        "ground_patch": np.column_stack(
            [rng.uniform(8, 10, 400), rng.uniform(0, 2, 400), rng.normal(0, 0.02, 400)]
        ),
        "leaning_log": _cylinder(rng, 0, 6, 0.0, 3.0, tilt_deg=70),
        "crown_blob": rng.normal([0, -7, 8], 0.8, (600, 3)),
        "floating": _cylinder(rng, -6, 0, 5.0, 9.0),
        "speck": rng.normal([3, 3, 1], 0.02, (4, 3)),
    }
    xyz = np.vstack(list(parts.values()))
    which = np.concatenate([[k] * len(v) for k, v in parts.items()])
    height = xyz[:, 2].astype(np.float32)  # flat ground at z = 0
    return xyz, which, height


def test_only_the_stem_survives(scene):
    xyz, which, height = scene
    label = np.ones(len(xyz), np.uint8)
    out, inst, counts = refine_stems(
        xyz, label, RefineSettings(band_m=None, **SHAPE_ONLY), height_m=height
    )
    assert out[which == "stem"].all()
    assert not out[which != "stem"].any()
    assert set(np.unique(inst[which == "stem"])) == {1}
    assert (inst[which != "stem"] == 0).all() and inst.dtype == np.uint32
    assert counts["kept"] == 1 and counts["instances"] == 5
    assert counts["rejected_height"] == 1  # the ground patch
    # the log is tilted; the round crown blob has no direction (tilted or not elongated)
    assert counts["rejected_tilt"] + counts["rejected_elongation"] == 2
    assert counts["rejected_base"] == 1  # the floating piece
    assert counts["rejected_small"] >= 4  # the speck and stray points of the blob
    assert counts["points_removed"] == int((which != "stem").sum())


def test_without_heights_the_base_test_is_skipped(scene):
    xyz, which, _ = scene
    out, inst, counts = refine_stems(
        xyz, np.ones(len(xyz), np.uint8), RefineSettings(band_m=None, **SHAPE_ONLY)
    )
    assert out[which == "floating"].all() and counts["kept"] == 2
    assert set(np.unique(inst[out == 1])) == {1, 2}


def test_features_and_unlabelled_and_invalid_points(scene):
    xyz, which, height = scene
    label = (which == "stem").astype(np.uint8)
    xyz = xyz.copy()
    xyz[0] = np.nan  # an invalid point is never stem
    out, inst, _ = refine_stems(xyz, label, RefineSettings(**SHAPE_ONLY), height_m=height)
    assert out[0] == 0 and inst[0] == 0
    assert out.sum() == label.sum() - 1
    f = instance_features(xyz[1:600], np.zeros(599, np.int64), height[1:600])
    assert f["z_extent"][0] == pytest.approx(6.0, abs=0.1)
    assert f["tilt_deg"][0] < 2 and f["elongation"][0] > 10
    assert f["base_height_m"][0] == pytest.approx(0.0, abs=0.05)
    with pytest.raises(ConfigError, match="max_tilt_deg"):
        refine_stems(xyz, label, RefineSettings(max_tilt_deg=0))
    empty, einst, counts = refine_stems(xyz, np.zeros(len(xyz), np.uint8))
    assert not empty.any() and not einst.any() and counts["instances"] == 0


def test_pieces_of_one_stem_are_joined(scene):
    """An upper piece of a stem, cut off by a crown, joins its stem; a lone one does not."""
    xyz, which, height = scene
    rng = np.random.default_rng(4)
    upper = _cylinder(rng, 5, 0, 7.5, 10.0, n=300)
    xyz = np.vstack([xyz, upper])
    which = np.r_[which, ["upper"] * len(upper)]
    height = np.r_[height, upper[:, 2]].astype(np.float32)
    out, inst, counts = refine_stems(
        xyz, np.ones(len(xyz), np.uint8), RefineSettings(band_m=None, **SHAPE_ONLY), height_m=height
    )
    assert out[which == "upper"].all() and out[which == "stem"].all()
    assert set(np.unique(inst[(which == "upper") | (which == "stem")])) == {1}
    assert not out[which == "floating"].any()
    assert counts["kept"] == 1 and counts["joined"] == 1
    # Without joining, the upper piece is floating and dropped.
    out, _, counts = refine_stems(
        xyz,
        np.ones(len(xyz), np.uint8),
        RefineSettings(join_distance_m=None, band_m=None, **SHAPE_ONLY),
        height_m=height,
    )
    assert not out[which == "upper"].any() and counts["joined"] == 0


def test_a_stem_seen_as_short_strips_is_one_stem():
    """A stem seen only through gaps, as strips each shorter than min_height_m, on one axis:
    joined, they span 4 m and are one stem; a lone strip is still rejected, and
    ``join_short: false`` rejects every strip before the joining."""
    rng = np.random.default_rng(7)
    strips = [_cylinder(rng, 5, 0, z, z + 0.8, r=0.08, n=200) for z in (0.0, 1.6, 3.2)]
    lone = _cylinder(rng, -5, 0, 0.0, 0.8, r=0.08, n=200)
    xyz = np.vstack([*strips, lone])
    which = np.repeat(["stem", "lone"], [600, 200])
    height = xyz[:, 2].astype(np.float32)
    label = np.ones(len(xyz), np.uint8)
    settings = {"band_m": None, **SHAPE_ONLY}
    out, inst, counts = refine_stems(xyz, label, RefineSettings(**settings), height_m=height)
    assert out[which == "stem"].all() and set(np.unique(inst[which == "stem"])) == {1}
    assert not out[which == "lone"].any()
    assert counts["kept"] == 1 and counts["joined"] == 2 and counts["rejected_height"] == 1
    out, _, counts = refine_stems(
        xyz, label, RefineSettings(join_short=False, **settings), height_m=height
    )
    assert not out.any() and counts["rejected_height"] == 4


def test_bands_save_a_stem_merged_with_its_crown():
    """A stem whose labels run into a crown blob: whole, the instance is no stem; cut into
    height bands, the stem's pieces pass and are joined, the blob's pieces fail."""
    rng = np.random.default_rng(5)
    stem = _cylinder(rng, 4, 0, 0.0, 9.0, n=900)
    crown = rng.normal([4, 0, 10.0], [2.5, 2.5, 0.8], (6000, 3))  # wide and flat
    xyz = np.vstack([stem, crown])
    height = xyz[:, 2].astype(np.float32)
    label = np.ones(len(xyz), np.uint8)
    whole, _, _ = refine_stems(xyz, label, RefineSettings(band_m=None), height_m=height)
    assert not whole[:900].any()
    out, inst, counts = refine_stems(xyz, label, RefineSettings(band_m=3.0), height_m=height)
    assert out[:900][stem[:, 2] < 6.0].all()  # the stem below the crown's band
    assert set(np.unique(inst[:900][stem[:, 2] < 6.0])) == {1}
    assert out[900:].mean() < 0.2 and counts["kept"] == 1, (out[900:].mean(), counts)
    with pytest.raises(ConfigError, match="band_m"):
        refine_stems(xyz, label, RefineSettings(band_m=0))


def test_completion_labels_the_stem_points_the_network_missed():
    """Points on a kept stem's cylinder become stem; ground, crown and far points do not."""
    from cubeseg.pointcloud.refine import complete_stems

    rng = np.random.default_rng(6)
    stem = _cylinder(rng, 4, 0, 0.0, 9.0, n=1800)
    other = _cylinder(rng, 8, 0, 0.0, 6.0, n=300)  # another tree, 4 m away
    ground = np.column_stack([rng.uniform(2, 6, 500), rng.uniform(-2, 2, 500), np.zeros(500)])
    crown = rng.normal([4, 0, 15.0], [2.0, 2.0, 0.6], (800, 3))  # above the stem's reach
    xyz = np.vstack([stem, other, ground, crown])
    height = xyz[:, 2].astype(np.float32)
    is_ground = np.r_[np.zeros(2100, bool), np.ones(500, bool), np.zeros(800, bool)]
    label = np.zeros(len(xyz), np.uint8)
    seen = (stem[:, 2] < 2.0) | ((stem[:, 2] > 4.0) & (stem[:, 2] < 5.5))
    label[:1800][seen] = 1  # the network found two parts of the stem
    refined, inst, counts = refine_stems(xyz, label, height_m=height)
    assert counts["kept"] == 1
    done, inst2, added = complete_stems(
        xyz, refined, inst, ground=is_ground, height_m=height, foot_min_height_m=None
    )
    got = done[:1800] == 1
    # The gap between the two parts and the stem above the upper one are filled.
    assert got.all()
    assert added == int(got.sum() - refined[:1800].sum())
    assert set(np.unique(inst2[:1800][got])) == {1}
    assert not done[1800:].any()  # the other tree, the ground and the crown
    with pytest.raises(ConfigError, match="radius_tolerance_m"):
        complete_stems(xyz, refined, inst, radius_tolerance_m=-1)


def _wall(rng, x0, x1, y0, y1, z0, z1, n):
    return np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), rng.uniform(z0, z1, n)])


def test_a_pole_ends_in_free_space_and_a_stem_goes_on_into_its_crown():
    """The open-top test: seen through above its top, a pole is no stem; a stem whose
    crown (not labelled stem) lies above it is kept."""
    rng = np.random.default_rng(7)
    stem = _cylinder(rng, 5, 0, 0.0, 8.0, n=1500)
    crown = rng.normal([5, 0, 10.0], [1.0, 1.0, 1.0], (20000, 3))
    pole = _cylinder(rng, 0, 6, 0.0, 3.0, r=0.08, n=800)
    behind = _wall(rng, -3, 3, 25, 26, 0, 8, 20000)  # what the rays past the pole hit
    xyz = np.vstack([stem, crown, pole, behind])
    label = np.r_[np.ones(1500), np.zeros(20000), np.ones(800), np.zeros(20000)].astype(np.uint8)
    height = xyz[:, 2].astype(np.float32)
    out, inst, counts = refine_stems(xyz, label, height_m=height)
    assert out[:1500].all() and not out[21500:22300].any(), counts
    assert counts["kept"] == 1 and counts["rejected_open_top"] == 1
    kept, _, counts = refine_stems(xyz, label, RefineSettings(open_top_share=None), height_m=height)
    assert kept[21500:22300].all() and counts["kept"] == 2
    with pytest.raises(ConfigError, match="open_top_share"):
        refine_stems(xyz, label, RefineSettings(open_top_share=0))


def test_a_strip_under_the_apex_does_not_make_a_tree_a_pole():
    """A stem labelled up to 6 m and again in a 0.9 m strip just under its apex (9.6 m),
    with sky above: the open-top test looks above the tall pieces, where the stem goes on,
    not above the strip. A pole of the same pieces that ends at its strip is still one."""
    rng = np.random.default_rng(8)
    stem = _cylinder(rng, 5, 0, 0.0, 9.6, n=3000)
    pole = _cylinder(rng, 0, 6, 0.0, 6.8, r=0.08, n=1500)
    behind = np.vstack(
        [_wall(rng, 20, 21, -1.5, 1.5, 0, 50, 30000), _wall(rng, -1.5, 1.5, 20, 21, 0, 30, 20000)]
    )
    xyz = np.vstack([stem, pole, behind])
    z = xyz[:, 2]
    on_stem = np.r_[np.ones(3000, bool), np.zeros(1500 + 50000, bool)]
    on_pole = np.r_[np.zeros(3000, bool), np.ones(1500, bool), np.zeros(50000, bool)]
    label = (on_stem & ((z < 6.0) | (z > 8.7))) | (on_pole & ((z < 5.6) | (z > 6.0)))
    height = z.astype(np.float32)
    out, _, counts = refine_stems(xyz, label.astype(np.uint8), RefineSettings(band_m=None),
                                  height_m=height)  # fmt: skip
    assert out[on_stem & label].all() and not out[on_pole].any(), counts
    assert counts["kept"] == 1 and counts["rejected_open_top"] == 1


def test_a_pole_cut_by_a_height_band_ends_at_its_strip(monkeypatch):
    """A pole 3 m away labelled up to 1.8 m, which the 3 m height bands cut at 1.0 m into a
    tall piece and a short strip, and which goes on unlabelled to 2.55 m (the network's
    faces end below its top): the open-top test looks above the strip, where the rays pass
    over the pole. Above the tall piece alone, its own unlabelled top hides the sky (unless
    ``follow_top`` follows the pole up through it)."""
    from cubeseg.pointcloud import refine

    rng = np.random.default_rng(12)
    pole = _cylinder(rng, 0, 3, -1.2, 2.55, r=0.08, n=4000)
    behind = _wall(rng, -3, 3, 25, 26, -1.0, 40.0, 60000)  # what the rays past the pole hit
    xyz = np.vstack([pole, behind])
    on_pole = np.r_[np.ones(4000, bool), np.zeros(60000, bool)]
    label = (on_pole & (xyz[:, 2] < 1.8)).astype(np.uint8)
    height = (xyz[:, 2] + 2.0).astype(np.float32)  # the band edge (3 m) at z = 1.0
    out, _, counts = refine_stems(xyz, label, height_m=height)
    assert not out.any() and counts["rejected_open_top"] == 1, counts
    assert counts["joined"] >= 1  # the strip joined the tall piece
    monkeypatch.setattr(refine, "_COLUMN_GAP_M", -np.inf)  # the tall piece's top alone
    out, _, counts = refine_stems(xyz, label, RefineSettings(follow_top=False), height_m=height)
    assert out[label == 1].all() and counts["rejected_open_top"] == 0, counts
    out, _, counts = refine_stems(xyz, label, height_m=height)
    assert not out.any() and counts["rejected_open_top"] == 1, counts


def _near_column(rng, top_z, crown=False):
    """A column 3 m from the scanner from z = -1.5 up to ``top_z``, labelled up to the
    horizontal faces' edge (45 degrees: z < 2.9), a wall 25 m behind it up to 60 degrees of
    elevation, and with ``crown`` foliage around the column from 3.5 m up."""
    column = _cylinder(rng, 0, 3, -1.5, top_z, r=0.07, n=8000)
    behind = _wall(rng, -6, 6, 25, 26, -1.5, 43.0, 60000)
    parts = [column, behind]
    if crown:
        parts.append(rng.normal([0, 3, 5.5], [0.8, 0.8, 1.2], (20000, 3)))
    xyz = np.vstack(parts)
    on_column = np.zeros(len(xyz), bool)
    on_column[:8000] = True
    label = (on_column & (xyz[:, 2] < 2.9)).astype(np.uint8)
    return xyz, label, (xyz[:, 2] + 1.5).astype(np.float32), on_column


def test_a_pole_beside_the_scanner_ends_above_the_faces_edge():
    """A pole 3 m away, labelled up to the faces' edge (45 degrees) and scanned on up to
    its top at 4.4 m (56 degrees): above the labels its own unlabelled points hide the sky.
    ``follow_top`` follows it through them to its top and looks just above it, in the
    field of view (up to 59 degrees): it is seen through, a pole. Without, it is kept."""
    rng = np.random.default_rng(13)
    xyz, label, height, on = _near_column(rng, 4.4)
    out, _, counts = refine_stems(xyz, label, height_m=height)
    assert not out.any() and counts["rejected_open_top"] == 1, counts
    out, _, counts = refine_stems(xyz, label, RefineSettings(follow_top=False), height_m=height)
    assert out[label == 1].all() and counts["rejected_open_top"] == 0, counts


def test_a_stem_beside_the_scanner_followed_into_its_crown_or_out_of_view_is_kept():
    """The same column as a tree's stem: followed up into its crown's foliage it does not
    stand free; followed bare up to the field of view's edge (5.4 m, 61 degrees) nothing
    above it was looked at. Both are kept."""
    rng = np.random.default_rng(14)
    for top_z, crown in ((8.0, True), (5.4, False)):
        xyz, label, height, on = _near_column(rng, top_z, crown=crown)
        out, _, counts = refine_stems(xyz, label, height_m=height)
        assert out[label == 1].all() and counts["rejected_open_top"] == 0, (top_z, counts)


def test_a_stem_seen_only_above_something_nearer_is_kept():
    """The base test's exception: a stem piece from 4.5 m up whose lower part a nearer
    object hides (a shrub, a stem in front) is a stem; seen through below, it is not."""
    rng = np.random.default_rng(8)
    upper = _cylinder(rng, 6, 0, 4.5, 9.0, n=1000)
    crown = rng.normal([6, 0, 11.0], [1.0, 1.0, 1.0], (20000, 3))
    shrub = _wall(rng, 2.8, 3.2, -0.6, 0.6, 0.0, 2.6, 8000)  # hides z < 5.2 at x = 6
    below = _wall(rng, 9, 10, -1, 1, -1.0, 0.0, 3000)  # the ground seen past the stem
    base = [upper, crown, below]
    labels = [np.ones(1000), np.zeros(20000), np.zeros(3000)]
    xyz = np.vstack(base + [shrub])
    label = np.concatenate(labels + [np.zeros(8000)]).astype(np.uint8)
    height = np.maximum(xyz[:, 2], 0).astype(np.float32)
    out, _, counts = refine_stems(xyz, label, height_m=height)
    assert out[:1000].all() and counts["kept_occluded"] == 1, counts
    # Without the shrub the lower stem would have been seen: a floating piece.
    xyz2, label2 = np.vstack(base), np.concatenate(labels).astype(np.uint8)
    out2, _, counts2 = refine_stems(xyz2, label2, height_m=np.maximum(xyz2[:, 2], 0))
    assert not out2[:1000].any() and counts2["kept_occluded"] == 0
    out3, _, _ = refine_stems(xyz, label, RefineSettings(occluded_base=False), height_m=height)
    assert not out3[:1000].any()


def test_completion_takes_the_foot_that_the_ground_filter_took():
    """Ground points of a kept stem's foot (above the cloth) become stem; terrain not."""
    from cubeseg.pointcloud.refine import complete_stems

    rng = np.random.default_rng(9)
    stem = _cylinder(rng, 4, 0, 0.0, 9.0, n=1800)
    terrain = np.column_stack(
        [rng.uniform(3, 5, 2000), rng.uniform(-1, 1, 2000), rng.normal(0, 0.005, 2000)]
    )
    crown = rng.normal([4, 0, 12.0], [1.5, 1.5, 1.0], (2000, 3))
    xyz = np.vstack([stem, terrain, crown])
    height = xyz[:, 2].astype(np.float32)
    foot = np.r_[stem[:, 2] < 0.3, np.ones(2000, bool), np.zeros(2000, bool)]  # CSF: < 0.3 m
    label = np.zeros(len(xyz), np.uint8)
    label[:1800][stem[:, 2] >= 0.3] = 1
    label[foot] = 0
    refined, inst, _ = refine_stems(xyz, label, height_m=height)
    done, _, _ = complete_stems(xyz, refined, inst, ground=foot, height_m=height)
    feet = np.flatnonzero(foot[:1800] & (stem[:, 2] >= 0.03))
    assert feet.size > 20 and done[feet].all()
    # The terrain outside the stem's cylinder (about its radius + 0.15 m around the axis
    # through the visible half's centroid) stays ground.
    far = np.hypot(terrain[:, 0] - 4.0, terrain[:, 1]) > 0.5
    assert not done[1800:3800][far].any() and done[1800:3800].mean() < 0.05
    none, _, _ = complete_stems(
        xyz, refined, inst, ground=foot, height_m=height, foot_min_height_m=None
    )
    assert not none[foot].any()


def test_line_of_sight_near_the_zenith():
    """A stem beside the scanner goes on above 45 degrees: the steep rays to its axis meet
    it (the azimuth window of the candidate points widens with the elevation)."""
    from cubeseg.pointcloud.refine import line_of_sight

    rng = np.random.default_rng(10)
    stem = _cylinder(rng, 1.2, 0, -1.5, 12.0, r=0.1, n=20000)
    samples = np.array([[1.2, 0.0, z] for z in (2.0, 4.0, 8.0)])  # 59 to 81 degrees up
    hidden, surface = line_of_sight(stem, samples)
    assert (hidden | surface).all()  # not seen through: the stem goes on
    empty = np.array([[1.2, 0.0, 20.0]])  # above its top the ray passes
    h2, s2 = line_of_sight(stem, empty)
    assert not h2.any() and not s2.any()


def test_a_stem_beyond_the_field_of_view_is_not_open_at_the_top():
    """Above the scan's highest return no ray was sent: a stem beside the scanner seen up
    to the edge of the field of view is kept (nothing there was seen through)."""
    rng = np.random.default_rng(11)
    stem = _cylinder(rng, 1.5, 0, -1.5, 1.4, r=0.12, n=3000)  # up to 43 degrees
    ground = _wall(rng, -10, 10, -10, 10, -1.55, -1.45, 20000)
    xyz = np.vstack([stem, ground])
    label = np.r_[np.ones(3000), np.zeros(20000)].astype(np.uint8)
    height = (xyz[:, 2] + 1.5).astype(np.float32)
    out, _, counts = refine_stems(xyz, label, height_m=height)
    assert out[:3000].all() and counts["rejected_open_top"] == 0
    # The same stem far off, where the rays above it were sent and passed: a pole.
    far = stem + [8.0, 0.0, 0.0]
    sky = rng.normal([30, 0, 20], 3.0, (20000, 3))  # returns far above: the FOV is open
    xyz2 = np.vstack([far, ground, sky])
    label2 = np.r_[np.ones(3000), np.zeros(40000)].astype(np.uint8)
    out2, _, counts2 = refine_stems(xyz2, label2, height_m=(xyz2[:, 2] + 1.5).astype(np.float32))
    assert not out2[:3000].any() and counts2["rejected_open_top"] == 1


def test_the_open_top_line_of_sight_covers_a_stem_beside_its_axis():
    """Where a nearer stem hides part of a stem, the piece's axis lies to one side of the
    stem: a line of sight 0.12 m beside a stem that goes on upward still meets it (the
    default width, 0.15 m), while one of 0.1 m passes beside it to the wall behind."""
    from cubeseg.pointcloud.refine import open_above

    rng = np.random.default_rng(12)
    stem = _cylinder(rng, 10, 0, 0.0, 10.0, r=0.1, n=6000)
    behind = _wall(rng, 20, 21, -3, 3, 0, 12, 40000)
    xyz = np.vstack([stem, behind])
    beside = dict(centroid=np.array([[10.0, 0.22, 1.0]]), axis=np.array([[0.0, 0.0, 1.0]]),
                  z_max=np.array([2.0]))  # fmt: skip
    assert open_above(xyz, **beside)[0] == 0.0
    assert open_above(xyz, **beside, half_width_m=0.1)[0] == 1.0


@pytest.mark.parametrize("budget", [1, 5000, 10**9])
def test_line_of_sight_is_the_brute_force_answer_whatever_the_batches(monkeypatch, budget):
    # direction cells and batches of samples (bounded memory): the answers of a test of
    # every point against every sample, for any batch size, also across the -pi/pi seam
    # and near the zenith (where a cone spans every azimuth)
    import cubeseg.pointcloud.sight as rf

    rng = np.random.default_rng(3)
    az = rng.uniform(-np.pi, np.pi, 20_000)
    el = np.r_[rng.uniform(-0.6, 1.2, az.size - 2000), rng.uniform(1.5, np.pi / 2, 2000)]
    r = rng.uniform(1.0, 30.0, az.size)
    xyz = np.c_[r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)]
    sa = np.r_[rng.uniform(-np.pi, np.pi, 200), np.pi - 1e-4, -np.pi + 1e-4, 0.3, 2.0]
    se = np.r_[rng.uniform(-0.5, 1.1, 202), np.pi / 2 - 0.01, np.pi / 2 - 1e-6]
    sr = np.r_[rng.uniform(2.0, 25.0, 202), 3.0, 5.0]
    samples = np.c_[sr * np.cos(se) * np.cos(sa), sr * np.cos(se) * np.sin(sa), sr * np.sin(se)]
    monkeypatch.setattr(rf, "_SIGHT_POINTS", budget)
    hidden, surface = rf.line_of_sight(xyz, samples, half_width_m=0.3)
    pr = np.linalg.norm(xyz, axis=1)
    u = xyz / pr[:, None]
    want_h, want_s = np.zeros(sa.size, bool), np.zeros(sa.size, bool)
    for i, p in enumerate(samples):
        rs = np.linalg.norm(p)
        near = np.linalg.norm(u - p / rs, axis=1) <= 2 * np.sin(0.3 / rs / 2)
        want_h[i] = (pr[near] < rs - 0.5).any()
        want_s[i] = (np.abs(pr[near] - rs) <= 0.5).any()
    np.testing.assert_array_equal(hidden, want_h)
    np.testing.assert_array_equal(surface, want_s)
    assert hidden.any() and surface.any() and not (hidden & surface).all()
    assert hidden[-2:].all()  # the cones at the zenith meet points at every azimuth


def test_the_completion_grid_finds_what_a_kd_tree_ball_query_finds():
    from scipy.spatial import cKDTree

    from cubeseg.pointcloud.complete import _DiskGrid

    rng = np.random.default_rng(8)
    xyz = np.c_[rng.uniform(-40, 40, (60_000, 2)), rng.uniform(-2, 20, 60_000)]
    xyz[::97] = np.nan  # invalid points are never candidates
    free = np.isfinite(xyz).all(axis=1) & (rng.random(xyz.shape[0]) < 0.8)
    cand = np.flatnonzero(free)
    centre = rng.uniform(-45, 45, (60, 2))
    reach = np.r_[rng.uniform(0.1, 3.0, 58), 0.0, 25.0]  # an empty disk, a huge one
    grid = _DiskGrid(xyz, free, centre, reach)
    tree = cKDTree(xyz[cand, :2])
    for k in range(centre.shape[0]):
        want = np.sort(cand[np.asarray(tree.query_ball_point(centre[k], reach[k]), dtype=int)])
        np.testing.assert_array_equal(np.sort(grid.within(k)), want)
    assert _DiskGrid(xyz, free, centre[:0], reach[:0]).sub.size == 0


def test_a_finite_mask_given_by_the_caller_gives_the_same_answer():
    """label_scan computes finite_rows once and hands it to the refinement, its line-of-sight
    index and the completion: the answer is the one they compute for themselves."""
    from cubeseg.pointcloud.arrays import finite_rows
    from cubeseg.pointcloud.refine import complete_stems

    rng = np.random.default_rng(9)
    stem = _cylinder(rng, 5, 0, 0.0, 8.0, n=1500)
    crown = rng.normal([5, 0, 10.0], [1.0, 1.0, 1.0], (20000, 3))
    pole = _cylinder(rng, 0, 6, 0.0, 3.0, r=0.08, n=800)
    behind = _wall(rng, -3, 3, 25, 26, 0, 8, 20000)
    xyz = np.vstack([stem, crown, pole, behind])
    xyz[rng.integers(0, xyz.shape[0], 300)] = np.nan  # invalid points
    label = np.r_[np.ones(1500), np.zeros(20000), np.ones(800), np.zeros(20000)].astype(np.uint8)
    label[::7] = 0  # what the completion adds back
    height = xyz[:, 2].astype(np.float32)
    finite = finite_rows(xyz)
    a = refine_stems(xyz, label, height_m=height)
    b = refine_stems(xyz, label, height_m=height, finite=finite)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]
    assert a[2]["kept"] == 1 and a[2]["rejected_open_top"] == 1  # the line of sight was used
    done_a = complete_stems(xyz, a[0], a[1], height_m=height)
    done_b = complete_stems(xyz, b[0], b[1], height_m=height, finite=finite)
    assert done_a[2] == done_b[2] > 0
    assert np.array_equal(done_a[0], done_b[0]) and np.array_equal(done_a[1], done_b[1])


def test_the_joining_in_blocks_gives_the_groups_of_one_block(monkeypatch):
    """The joining tests its piece pairs in blocks of rows (bounded memory): any block size
    gives the same groups as every pair at once."""
    from cubeseg.pointcloud import refine

    rng = np.random.default_rng(11)
    k = 400
    c = np.column_stack([rng.uniform(-8, 8, k), rng.uniform(-8, 8, k), rng.uniform(0, 15, k)])
    c[1::2, :2] = c[::2, :2] + rng.normal(0, 0.1, (k // 2, 2))  # pairs on one axis
    a = rng.normal([0, 0, 1], [0.1, 0.1, 0.02], (k, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    feats = {"centroid": c, "axis": a}
    shaped = rng.random(k) < 0.9
    whole, n_whole = refine._join_pieces(feats, shaped, 0.5)
    assert n_whole > 50
    for pairs in (1, 7 * k, k * k):
        monkeypatch.setattr(refine, "_PAIRS", pairs)
        group, n = refine._join_pieces(feats, shaped, 0.5)
        assert n == n_whole and np.array_equal(group, whole)


def test_the_followed_column_is_the_same_whatever_the_batches(monkeypatch):
    """column_end gathers the points around the columns in batches of columns: one column
    a batch gives the same ends and the same answers as all in one."""
    from cubeseg.pointcloud import sight

    rng = np.random.default_rng(15)
    xyz, label, height, _ = _near_column(rng, 4.4, crown=False)
    extra = _cylinder(rng, 6, 0, -1.5, 3.0, r=0.1, n=3000)
    xyz = np.vstack([xyz, extra])
    index = sight._SightIndex.build(xyz, (0.0, 0.0, 0.0))
    args = (np.array([[0.0, 3.0, 1.0], [6.0, 0.0, 0.5]]), np.array([[0, 0, 1.0], [0, 0, 1.0]]),
            np.array([2.9, 1.0]), np.array([0.07, 0.1]))  # fmt: skip
    want = sight.column_end(index, *args)
    monkeypatch.setattr(sight, "_SIGHT_POINTS", 1)
    got = sight.column_end(index, *args)
    assert np.array_equal(want[0], got[0]) and np.array_equal(want[1], got[1])
    assert want[0][0] == pytest.approx(4.4, abs=0.05) and want[1][0]  # the pole: free to its top
    assert want[0][1] == pytest.approx(3.0, abs=0.05) and want[1][1]
