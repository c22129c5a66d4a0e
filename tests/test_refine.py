"""Tests of the 3D refinement: which stem instances look like stems."""

from __future__ import annotations

import numpy as np
import pytest

from cubeseg.errors import ConfigError
from cubeseg.refine import instance_features, refine_stems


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
    out, inst, counts = refine_stems(xyz, label, height_m=height, band_m=None)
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
    out, inst, counts = refine_stems(xyz, np.ones(len(xyz), np.uint8), band_m=None)
    assert out[which == "floating"].all() and counts["kept"] == 2
    assert set(np.unique(inst[out == 1])) == {1, 2}


def test_features_and_unlabelled_and_invalid_points(scene):
    xyz, which, height = scene
    label = (which == "stem").astype(np.uint8)
    xyz = xyz.copy()
    xyz[0] = np.nan  # an invalid point is never stem
    out, inst, _ = refine_stems(xyz, label, height_m=height)
    assert out[0] == 0 and inst[0] == 0
    assert out.sum() == label.sum() - 1
    f = instance_features(xyz[1:600], np.zeros(599, np.int64), height[1:600])
    assert f["z_extent"][0] == pytest.approx(6.0, abs=0.1)
    assert f["tilt_deg"][0] < 2 and f["elongation"][0] > 10
    assert f["base_height_m"][0] == pytest.approx(0.0, abs=0.05)
    with pytest.raises(ConfigError, match="max_tilt_deg"):
        refine_stems(xyz, label, max_tilt_deg=0)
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
    out, inst, counts = refine_stems(xyz, np.ones(len(xyz), np.uint8), height_m=height, band_m=None)
    assert out[which == "upper"].all() and out[which == "stem"].all()
    assert set(np.unique(inst[(which == "upper") | (which == "stem")])) == {1}
    assert not out[which == "floating"].any()
    assert counts["kept"] == 1 and counts["joined"] == 1
    # Without joining, the upper piece is floating and dropped.
    out, _, counts = refine_stems(
        xyz, np.ones(len(xyz), np.uint8), height_m=height, join_distance_m=None, band_m=None
    )
    assert not out[which == "upper"].any() and counts["joined"] == 0


def test_bands_save_a_stem_merged_with_its_crown():
    """A stem whose labels run into a crown blob: whole, the instance is no stem; cut into
    height bands, the stem's pieces pass and are joined, the blob's pieces fail."""
    rng = np.random.default_rng(5)
    stem = _cylinder(rng, 4, 0, 0.0, 9.0, n=900)
    crown = rng.normal([4, 0, 10.0], [2.5, 2.5, 0.8], (6000, 3))  # wide and flat
    xyz = np.vstack([stem, crown])
    height = xyz[:, 2].astype(np.float32)
    label = np.ones(len(xyz), np.uint8)
    whole, _, _ = refine_stems(xyz, label, height_m=height, band_m=None)
    assert not whole[:900].any()
    out, inst, counts = refine_stems(xyz, label, height_m=height, band_m=3.0)
    assert out[:900][stem[:, 2] < 6.0].all()  # the stem below the crown's band
    assert set(np.unique(inst[:900][stem[:, 2] < 6.0])) == {1}
    assert out[900:].mean() < 0.2 and counts["kept"] == 1, (out[900:].mean(), counts)
    with pytest.raises(ConfigError, match="band_m"):
        refine_stems(xyz, label, band_m=0)


def test_completion_labels_the_stem_points_the_network_missed():
    """Points on a kept stem's cylinder become stem; ground, crown and far points do not."""
    from cubeseg.refine import complete_stems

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
    done, inst2, added = complete_stems(xyz, refined, inst, ground=is_ground, height_m=height)
    got = done[:1800] == 1
    # The gap between the two parts and 2 m above the upper one are filled.
    assert got[stem[:, 2] < 7.4].all()
    assert added == int(got.sum() - refined[:1800].sum())
    assert set(np.unique(inst2[:1800][got])) == {1}
    assert not done[1800:].any()  # the other tree, the ground and the crown
    with pytest.raises(ConfigError, match="radius_tolerance_m"):
        complete_stems(xyz, refined, inst, radius_tolerance_m=-1)
