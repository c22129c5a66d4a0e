"""The line-of-sight tests of the refinement on a cloud of several scans (``Stations``).

Each scene is built here per station: a station's points are what it saw (the halves of
the stems facing it, its own ground, what stands in its way), from its own origin, all in
one plot frame with the ground at z = 0.
"""

from __future__ import annotations

import numpy as np
import pytest

from cubeseg.pointcloud.refine import RefineSettings, Stations, open_above, refine_stems
from cubeseg.pointcloud.sight import _SightIndex

A = (0.0, 0.0, 1.5)
B = (12.0, 0.0, 1.5)


def _half_cylinder(rng, x, z0, z1, facing, r=0.15, n=1000):
    """The half of a vertical cylinder at ``(x, 0)`` that a station at ``facing`` sees."""
    toward = np.arctan2(facing[1], facing[0] - x)
    t = toward + rng.uniform(-np.pi / 2, np.pi / 2, n)
    return np.column_stack([x + r * np.cos(t), r * np.sin(t), rng.uniform(z0, z1, n)])


def _box(rng, lo, hi, n):
    return rng.uniform(lo, hi, (n, 3))


def _cloud(parts):
    """``(xyz, label, station index)`` of ``[(station, points, label), ...]``."""
    xyz = np.vstack([p for _, p, _ in parts])
    label = np.concatenate([np.full(len(p), lab, np.uint8) for _, p, lab in parts])
    station = np.concatenate([np.full(len(p), s, np.uint8) for s, p, _ in parts])
    return xyz, label, station


def _refine(xyz, label, **kw):
    return refine_stems(xyz, label, height_m=xyz[:, 2].astype(np.float32), **kw)


def _only(xyz, label, station, s):
    keep = station == s
    return xyz[keep], label[keep]


@pytest.fixture
def foot_scene():
    """A stem seen from 4.6 m up under its crown; a wall hides its lower part from A; B,
    on the other side, sees the same stem, its crown and the ground past its foot."""
    rng = np.random.default_rng(21)
    parts = []
    for s, origin in enumerate((A, B)):
        parts += [
            (s, _half_cylinder(rng, 6.0, 4.6, 11.0, origin), 1),
            (s, rng.normal([6.0, 0.0, 12.5], 1.0, (20000, 3)), 0),  # the crown
            (s, _box(rng, [origin[0] - 6, -3, -0.01], [origin[0] + 6, 3, 0.01], 10000), 0),
        ]
    parts.append((0, _box(rng, [2.8, -0.6, 0.0], [3.2, 0.6, 4.0], 8000), 0))  # A's shrub
    return _cloud(parts)


def test_a_foot_hidden_from_one_station_but_seen_clear_from_another_is_not_hidden(foot_scene):
    xyz, label, station = foot_scene
    stem = label == 1
    a_xyz, a_label = _only(xyz, label, station, 0)
    out, _, counts = _refine(a_xyz, a_label, origin=A)
    assert out[a_label == 1].all() and counts["kept_occluded"] == 1, counts
    # B looked at the foot and saw nothing nearer: it is missing, not hidden.
    two = Stations(origins=[A, B], index=station)
    out, inst, counts = _refine(xyz, label, stations=two)
    assert not out[stem].any() and counts["kept_occluded"] == 0, counts
    assert counts["kept"] == 0 and counts["rejected_base"] >= 1 and not inst.any()
    # Hidden from B too (a shrub in B's way as well): hidden from every station, kept.
    rng = np.random.default_rng(22)
    shrub_b = _box(rng, [8.8, -0.6, 0.0], [9.2, 0.6, 4.0], 8000)
    xyz2, label2 = np.vstack([xyz, shrub_b]), np.r_[label, np.zeros(8000, np.uint8)]
    station2 = np.r_[station, np.ones(8000, np.uint8)]
    out2, _, counts2 = _refine(xyz2, label2, stations=Stations(origins=[A, B], index=station2))
    assert out2[: stem.size][stem].all() and counts2["kept_occluded"] == 1, counts2


@pytest.fixture
def pole_scene():
    """A 3 m pole between A and B; A sees through above its top (nothing behind it within
    the lines of sight), a wall hides B's view above 2.5 m at the pole; far crowns give
    both stations a field of view up to about 40 degrees or more."""
    rng = np.random.default_rng(23)
    parts = []
    for s, origin in enumerate((A, B)):
        parts += [
            (s, _half_cylinder(rng, 6.0, 0.0, 3.0, origin, r=0.08, n=800), 1),
            (s, _box(rng, [origin[0] - 6, -3, -0.01], [origin[0] + 6, 3, 0.01], 10000), 0),
            (s, rng.normal([-10.0, 10.0, 20.0], 2.0, (5000, 3)), 0),
            (s, _box(rng, [8.8, -0.6, 2.5], [9.2, 0.6, 6.0], 8000), 0),  # the wall
        ]
    return _cloud(parts)


def test_a_pole_seen_through_from_one_station_stays_seen_through(pole_scene):
    xyz, label, station = pole_scene
    pole = label == 1
    a_xyz, a_label = _only(xyz, label, station, 0)
    _, _, counts = _refine(a_xyz, a_label, origin=A)
    assert counts["rejected_open_top"] == 1 and counts["kept"] == 0, counts
    b_xyz, b_label = _only(xyz, label, station, 1)
    out, _, counts = _refine(b_xyz, b_label, origin=B)  # B's view of the top is hidden
    assert out[b_label == 1].all() and counts["rejected_open_top"] == 0, counts
    out, _, counts = _refine(xyz, label, stations=Stations(origins=[A, B], index=station))
    assert not out[pole].any() and counts["rejected_open_top"] == 1, counts


def test_open_above_combines_the_stations_sample_by_sample(pole_scene):
    """Seen through by one station and hidden from another: seen through; a surface seen by
    any station: not; a station whose field of view ends below the samples is not asked."""
    xyz, _, station = pole_scene
    a = _SightIndex.build(xyz[station == 0], A)
    b = _SightIndex.build(xyz[station == 1], B)
    rng = np.random.default_rng(24)
    sign = _box(rng, [5.8, -0.3, 3.4], [6.2, 0.3, 5.2], 4000)  # something on the pole's axis
    b_surface = _SightIndex.build(np.vstack([xyz[station == 1], sign]), B)
    blind = _SightIndex.build(_box(rng, [0, -16, -0.01], [12, -4, 0.01], 5000), (6.0, -10.0, 1.5))
    pole = dict(centroid=np.array([[6.0, 0.0, 1.5]]), axis=np.array([[0.0, 0.0, 1.0]]),
                z_max=np.array([3.0]))  # fmt: skip
    assert open_above(a, **pole)[0] == 1.0
    assert open_above(b, **pole)[0] == 0.0
    assert open_above([a, b], **pole)[0] == 1.0 == open_above([b, a], **pole)[0]
    assert open_above([a, b_surface], **pole)[0] == 0.0
    assert np.isnan(open_above([blind], **pole)[0])  # nothing known: not judged
    assert open_above([blind, a], **pole)[0] == 1.0
    assert open_above([b, blind], **pole)[0] == 0.0  # blind sent no ray there: saw nothing


@pytest.mark.parametrize("scene", ["foot_scene", "pole_scene"])
def test_one_station_is_the_scan_and_its_origin(request, scene):
    xyz, label, station = request.getfixturevalue(scene)
    xyz, label = _only(xyz, label, station, 0)
    want = _refine(xyz, label, origin=A)
    one = Stations(origins=np.array([A]), index=np.zeros(len(xyz), np.uint8))
    got = _refine(xyz, label, stations=one)
    assert np.array_equal(want[0], got[0]) and np.array_equal(want[1], got[1])
    assert want[2] == got[2] and (want[2]["kept_occluded"] or want[2]["rejected_open_top"])
    # A station with no point saw nothing and changes nothing.
    idle = Stations(origins=np.array([A, (30.0, 30.0, 1.5)]), index=one.index)
    again = _refine(xyz, label, stations=idle)
    assert np.array_equal(want[0], again[0]) and want[2] == again[2]


def test_stations_are_checked():
    with pytest.raises(ValueError, match=r"origins of shape \(3,\): expected \(S, 3\)"):
        Stations(origins=A, index=np.zeros(2, int))
    with pytest.raises(ValueError, match=r"origins of shape \(0, 3\)"):
        Stations(origins=np.zeros((0, 3)), index=np.zeros(0, int))
    with pytest.raises(ValueError, match="origin of station 1 is .*expected finite"):
        Stations(origins=[A, (np.nan, 0, 0)], index=np.zeros(2, int))
    with pytest.raises(ValueError, match="index holds station 2: expected 0 .. 1"):
        Stations(origins=[A, B], index=np.array([0, 2, 1]))
    with pytest.raises(ValueError, match="index holds station -1"):
        Stations(origins=[A, B], index=np.array([0, -1]))
    with pytest.raises(ValueError, match="expected a 1-D array of integers"):
        Stations(origins=[A, B], index=np.array([0.0, 1.0]))
    st = Stations(origins=[A, B], index=np.array([0, 1, 1], np.uint8))
    assert st.n_stations == 2 and st.origins.dtype == np.float64
    xyz = np.random.default_rng(1).normal(size=(4, 3))
    with pytest.raises(ValueError, match="index has 3 entries for a cloud of 4 points"):
        refine_stems(xyz, np.ones(4, np.uint8), stations=st)
    with pytest.raises(ValueError, match="origin and stations given"):
        refine_stems(xyz[:3], np.ones(3, np.uint8), origin=A, stations=st)
    # Without any line-of-sight test the stations are not needed, but still checked.
    settings = RefineSettings(min_points=1, occluded_base=False, open_top_share=None)
    _, _, counts = refine_stems(xyz[:3], np.ones(3, np.uint8), settings, stations=st)
    assert counts["instances"] == 3


def test_a_pole_beside_one_station_is_followed_to_its_top():
    """A pole 3 m from A, labelled from A up to A's 45 degrees (z < 4.5), its top at 5.9 m
    (56 degrees from A); B, 9 m away, sees it only up to 2.6 m over a wall. The column is
    followed through A's unlabelled points to its top, and A sees through just above it
    while B's line of sight there is hidden: a pole. Without ``follow_top``, kept."""
    rng = np.random.default_rng(25)
    parts = [
        (0, _half_cylinder(rng, 3.0, 0.0, 4.5, A, r=0.07, n=6000), 1),
        (0, _half_cylinder(rng, 3.0, 4.5, 5.9, A, r=0.07, n=2000), 0),
        (0, _box(rng, [25, -8, 0], [26, 8, 46], 60000), 0),  # what A's rays past it hit
        (1, _half_cylinder(rng, 3.0, 0.0, 2.6, B, r=0.07, n=3000), 1),
        (1, _box(rng, [8.0, -3, 2.0], [8.2, 3, 12.0], 20000), 0),  # B's wall
    ]
    xyz, label, station = _cloud(parts)
    stations = Stations(origins=[A, B], index=station)
    out, _, counts = _refine(xyz, label, stations=stations)
    assert not out.any() and counts["rejected_open_top"] == 1, counts
    out, _, counts = _refine(
        xyz, label, settings=RefineSettings(follow_top=False), stations=stations
    )
    assert out[label == 1].all() and counts["rejected_open_top"] == 0, counts
