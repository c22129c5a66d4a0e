"""Tests of cubeseg.projection.reproject: face probabilities back onto points, and label_scan end to end."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import laspy
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import zarr
from hypothesis import given, settings
from hypothesis import strategies as st

from cubeseg.errors import ConfigError, FormatError
from cubeseg.io.stores import GROUND_SCHEMA
from cubeseg.projection.reproject import ReprojectSettings, label_scan, reproject_probabilities

# --------------------------------------------------------------------------- array level


def _one_view_case():
    """1 view, 1 face of 2x2 pixels; 5 points.

    p0 wins pixel 0 (range 1.0, prob 0.9); p1 lies behind it in pixel 0 (range 2.0);
    p2 wins pixel 1 (range 1.5, prob 0.2) and is p1's nearest 3D neighbour;
    p3 is on no written face; p4 is the second point of pixel 1, just behind p2 (1.55).
    """
    face = np.array([[0, 0, 0, -1, 0]], dtype=np.int8)
    pixel = np.array([[0, 0, 1, -1, 1]], dtype=np.int32)
    rng = np.array([1.0, 2.0, 1.5, 3.0, 1.55], dtype=np.float32)
    depth = np.full((1, 1, 2, 2), np.nan, dtype=np.float32)
    prob = np.full((1, 1, 2, 2), np.nan, dtype=np.float32)
    depth[0, 0, 0, 0], prob[0, 0, 0, 0] = 1.0, 0.9
    depth[0, 0, 0, 1], prob[0, 0, 0, 1] = 1.5, 0.2
    xyz = np.array(
        [[1.0, 0, 0], [2.0, 0.5, 0], [1.5, 0.6, 0], [0, 0, 3.0], [1.55, 0.6, 0]], dtype=np.float64
    )
    return face, pixel, rng, depth, prob, xyz


def test_pixel_mode_gives_every_point_of_a_pixel_its_probability():
    face, pixel, rng, depth, prob, xyz = _one_view_case()
    p, n = reproject_probabilities(face, pixel, rng, depth, prob, mode="pixel")
    assert p.dtype == np.float32 and n.dtype == np.uint8
    np.testing.assert_array_equal(p[[0, 1, 2, 4]], np.float32([0.9, 0.9, 0.2, 0.2]))
    assert np.isnan(p[3])
    np.testing.assert_array_equal(n, [1, 1, 1, 0, 1])


def test_depth_mode_labels_hidden_points_from_labelled_neighbours():
    face, pixel, rng, depth, prob, xyz = _one_view_case()
    p, n = reproject_probabilities(
        face, pixel, rng, depth, prob, xyz=xyz, mode="depth", depth_tolerance=0.05, neighbours=1
    )
    # p1 is hidden behind p0: its nearest directly labelled neighbour is p2 (0.2), not p0 (0.9)
    np.testing.assert_array_equal(p[[0, 1, 2, 4]], np.float32([0.9, 0.2, 0.2, 0.2]))
    assert np.isnan(p[3])
    np.testing.assert_array_equal(n, [1, 1, 1, 0, 1])  # hidden points count as seen
    # two neighbours: the mean of p2 and p4 (both 0.2) - p4 is within 5 % of p2's depth
    p2, _ = reproject_probabilities(face, pixel, rng, depth, prob, xyz=xyz, neighbours=2)
    np.testing.assert_allclose(p2[1], 0.2, rtol=1e-6)
    # three neighbours take p0 in as well
    p3, _ = reproject_probabilities(face, pixel, rng, depth, prob, xyz=xyz, neighbours=3)
    np.testing.assert_allclose(p3[1], (0.2 + 0.2 + 0.9) / 3, rtol=1e-6)


def test_depth_tolerance_is_relative_to_the_pixel_depth():
    face, pixel, rng, depth, prob, xyz = _one_view_case()
    # p4 (1.55) is 3.3 % behind p2 (1.5): direct at 5 %, hidden at 2 %
    xyz2 = xyz.copy()
    xyz2[4] = [1.0, 0.01, 0.0]  # put p4 next to p0, so a neighbour label would show
    p_wide, _ = reproject_probabilities(
        face, pixel, rng, depth, prob, xyz=xyz2, depth_tolerance=0.05, neighbours=1
    )
    p_tight, _ = reproject_probabilities(
        face, pixel, rng, depth, prob, xyz=xyz2, depth_tolerance=0.02, neighbours=1
    )
    assert p_wide[4] == np.float32(0.2)  # its own pixel
    assert p_tight[4] == np.float32(0.9)  # hidden: nearest labelled point is p0


def test_views_are_averaged_over_the_views_that_labelled_the_point():
    # p0 seen directly in both views (0.2 and 0.6); p1 direct in view 0 only, hidden in view 1
    # behind p0; p2 on a face in view 1 only; p3 on no face in any view.
    face = np.array([[0, 0, -1, -1], [1, 1, 1, -1]], dtype=np.int8)
    pixel = np.array([[0, 1, -1, -1], [3, 3, 0, -1]], dtype=np.int32)
    rng = np.array([2.0, 4.0, 1.0, 1.0], dtype=np.float32)
    depth = np.full((2, 2, 2, 2), np.nan, dtype=np.float32)
    prob = np.full((2, 2, 2, 2), np.nan, dtype=np.float32)
    depth[0, 0].flat[0], prob[0, 0].flat[0] = 2.0, 0.2
    depth[0, 0].flat[1], prob[0, 0].flat[1] = 4.0, 0.8
    depth[1, 1].flat[3], prob[1, 1].flat[3] = 2.0, 0.6
    depth[1, 1].flat[0], prob[1, 1].flat[0] = 1.0, 0.1
    xyz = np.eye(4, 3) * 5
    p, n = reproject_probabilities(face, pixel, rng, depth, prob, xyz=xyz, mode="depth")
    np.testing.assert_allclose(p[:3], [0.4, 0.8, 0.1], rtol=1e-6)
    assert np.isnan(p[3])
    np.testing.assert_array_equal(n, [2, 2, 1, 0])
    pp, npx = reproject_probabilities(face, pixel, rng, depth, prob, mode="pixel")
    np.testing.assert_allclose(pp[:3], [0.4, (0.8 + 0.6) / 2, 0.1], rtol=1e-6)
    np.testing.assert_array_equal(npx, n)


def test_unknown_mode_lists_the_valid_ones():
    face, pixel, rng, depth, prob, xyz = _one_view_case()
    with pytest.raises(ConfigError, match=r"'nearest'.*pixel, depth"):
        reproject_probabilities(face, pixel, rng, depth, prob, xyz=xyz, mode="nearest")


def test_bad_settings_and_missing_xyz():
    face, pixel, rng, depth, prob, xyz = _one_view_case()
    with pytest.raises(ConfigError, match="depth_tolerance"):
        reproject_probabilities(face, pixel, rng, depth, prob, xyz=xyz, depth_tolerance=0)
    with pytest.raises(ConfigError, match="neighbours"):
        reproject_probabilities(face, pixel, rng, depth, prob, xyz=xyz, neighbours=0)
    with pytest.raises(ValueError, match="depth mode needs xyz"):
        reproject_probabilities(face, pixel, rng, depth, prob, mode="depth")


@st.composite
def _stores(draw):
    """Random but self-consistent faces/depth/prob: depth is the true nearest range per pixel."""
    v = draw(st.integers(1, 3))
    f = draw(st.integers(1, 2))
    s = draw(st.integers(1, 3))
    n = draw(st.integers(1, 40))
    seed = draw(st.integers(0, 2**32 - 1))
    r = np.random.default_rng(seed)
    face = r.integers(-1, f, size=(v, n)).astype(np.int8)
    pixel = np.where(face >= 0, r.integers(0, s * s, size=(v, n)), -1).astype(np.int32)
    rng = r.uniform(0.5, 30, n).astype(np.float32)
    depth = np.full((v, f, s, s), np.nan, dtype=np.float32)
    for vi in range(v):
        for i in np.flatnonzero(face[vi] >= 0):
            cell = depth[vi, face[vi, i]].reshape(-1)
            p = pixel[vi, i]
            cell[p] = rng[i] if np.isnan(cell[p]) else min(cell[p], rng[i])
    prob = np.where(np.isnan(depth), np.nan, r.random(depth.shape)).astype(np.float32)
    xyz = r.normal(size=(n, 3)) * 10
    return face, pixel, rng, depth, prob, xyz


@settings(max_examples=60, deadline=None)
@given(_stores())
def test_laws(case):
    face, pixel, rng, depth, prob, xyz = case
    pp, npx = reproject_probabilities(face, pixel, rng, depth, prob, mode="pixel")
    pd, nd = reproject_probabilities(face, pixel, rng, depth, prob, xyz=xyz, mode="depth")
    seen = (face >= 0).sum(axis=0)
    # n_views counts the views whose face holds the point, in both modes
    np.testing.assert_array_equal(npx, seen)
    np.testing.assert_array_equal(nd, seen)
    # a point is unlabelled exactly when no view saw it
    np.testing.assert_array_equal(np.isnan(pp), seen == 0)
    np.testing.assert_array_equal(np.isnan(pd), seen == 0)
    # probabilities stay in [0, 1]
    assert np.all((pp[seen > 0] >= 0) & (pp[seen > 0] <= 1))
    assert np.all((pd[seen > 0] >= 0) & (pd[seen > 0] <= 1))
    # a huge tolerance turns depth mode into pixel mode
    pw, _ = reproject_probabilities(
        face, pixel, rng, depth, prob, xyz=xyz, mode="depth", depth_tolerance=1e9
    )
    np.testing.assert_array_equal(pw, pp)
    # every pixel's winning point keeps its pixel's value in depth mode when seen in one view
    single = seen == 1
    for i in np.flatnonzero(single):
        vi = int(np.flatnonzero(face[:, i] >= 0)[0])
        d = depth[vi, face[vi, i]].reshape(-1)[pixel[vi, i]]
        if rng[i] == d:
            assert pd[i] == pp[i]


@settings(max_examples=30, deadline=None)
@given(_stores(), st.integers(1, 7))
def test_points_in_blocks_give_the_same_labels(case, block):
    # each view is walked in blocks of points (bounded memory): any block size, same result
    import cubeseg.projection.reproject as rp

    face, pixel, rng, depth, prob, xyz = case
    whole = {m: reproject_probabilities(face, pixel, rng, depth, prob, xyz=xyz, mode=m)
             for m in ("pixel", "depth")}  # fmt: skip
    saved = rp._VIEW_BLOCK
    rp._VIEW_BLOCK = block
    try:
        for m, (p_whole, n_whole) in whole.items():
            p_blocks, n_blocks = reproject_probabilities(
                face, pixel, rng, depth, prob, xyz=xyz, mode=m
            )
            assert p_blocks.tobytes() == p_whole.tobytes()
            np.testing.assert_array_equal(n_blocks, n_whole)
    finally:
        rp._VIEW_BLOCK = saved


# --------------------------------------------------------------------------- files


def _write_las(path: Path, n: int, seed: int = 0) -> laspy.LasData:
    rng = np.random.default_rng(seed)
    hdr = laspy.LasHeader(version="1.4", point_format=7)
    hdr.scales = np.array([0.001] * 3)
    hdr.offsets = np.zeros(3)
    hdr.add_extra_dims(
        [laspy.ExtraBytesParams("gt_label", np.uint8), laspy.ExtraBytesParams("tree_id", np.int32)]
    )
    las = laspy.LasData(hdr)
    las.x, las.y, las.z = (rng.uniform(-10, 10, n) for _ in range(3))
    las.intensity = rng.integers(0, 65536, n, dtype=np.uint16)
    las.classification = rng.integers(0, 256, n, dtype=np.uint8)
    las.gt_label = rng.integers(0, 2, n, dtype=np.uint8)
    las.tree_id = rng.integers(0, 9, n, dtype=np.int32)
    las.gps_time = rng.uniform(0, 1e6, n)
    las.write(str(path))
    return laspy.read(str(path))


def _write_parquet(
    path: Path, xyz: np.ndarray, valid: np.ndarray, scan: str = "plot1", rng=None
) -> None:
    n = len(xyz)
    with np.errstate(invalid="ignore"):
        if rng is None:
            rng = np.linalg.norm(xyz, axis=1)
        polar = np.arccos(np.clip(xyz[:, 2] / rng, -1, 1))
    cols = {
        "point_id": pa.array(np.arange(n, dtype=np.uint64)),
        "x": pa.array(xyz[:, 0]),
        "y": pa.array(xyz[:, 1]),
        "z": pa.array(xyz[:, 2]),
        "range": pa.array(rng.astype(np.float32)),
        "azimuth": pa.array(np.arctan2(xyz[:, 1], xyz[:, 0]).astype(np.float32)),
        "polar": pa.array(polar.astype(np.float32)),
        "red": pa.array(np.full(n, 100, np.uint8)),
        "green": pa.array(np.full(n, 90, np.uint8)),
        "blue": pa.array(np.full(n, 80, np.uint8)),
        "valid": pa.array(valid),
    }
    meta = {
        "cubeseg.scan": scan,
        "cubeseg.source": "scan.laz",
        "cubeseg.source_sha256": "ab" * 32,
        "cubeseg.origin": json.dumps([0, 0, 0]),
        "cubeseg.yaw_deg": "0.0",
        "cubeseg.pose": "null",
        "cubeseg.color": "rgb",
        "cubeseg.n_points": str(n),
        "cubeseg.n_valid": str(int(valid.sum())),
        "cubeseg.version": "0.1.0",
    }
    pq.write_table(pa.table(cols).replace_schema_metadata(meta), str(path), row_group_size=1000)


def _write_faces(path, face, pixel, depth, *, faces, yaws, scan="plot1"):
    g = zarr.open_group(str(path), mode="w", zarr_format=3)
    v, f, s, _ = depth.shape
    g.create_array("point_face", data=face, chunks=(1, face.shape[1]))
    g.create_array("point_pixel", data=pixel, chunks=(1, face.shape[1]))
    g.create_array("depth", data=depth, chunks=(1, 1, s, s))
    g.create_array("rgb", data=np.zeros((v, f, s, s, 3), np.uint8), chunks=(1, 1, s, s, 3))
    g.create_array("point_index", data=np.full((v, f, s, s), -1, np.int64), chunks=(1, 1, s, s))
    g.create_array("count", data=np.zeros((v, f, s, s), np.uint32), chunks=(1, 1, s, s))
    g.attrs.update(
        {
            "faces": list(faces),
            "yaw_offsets_deg": list(yaws),
            "face_size": int(s),
            "scan": scan,
            "source_sha256": "ab" * 32,
            "cubeseg_version": "0.1.0",
        }
    )


def _write_pred(path, prob, *, faces, yaws, scan="plot1", face_size=None):
    g = zarr.open_group(str(path), mode="w", zarr_format=3)
    s = prob.shape[-1]
    g.create_array("prob", data=prob, chunks=(1, 1, s, s))
    g.attrs.update(
        {
            "dataset": "d1",
            "model": "results/models/d1.pt",
            "encoder": "vgg16",
            "inference_size": "native",
            "faces": list(faces),
            "yaw_offsets_deg": list(yaws),
            "face_size": int(face_size if face_size is not None else s),
            "scan": scan,
        }
    )


@pytest.fixture
def tiny(tmp_path):
    """The one-view case as files, plus an invalid 6th point (NaN coordinates, on no face)."""
    face, pixel, rng, depth, prob, xyz = _one_view_case()
    face = np.concatenate([face, [[-1]]], axis=1).astype(np.int8)
    pixel = np.concatenate([pixel, [[-1]]], axis=1).astype(np.int32)
    xyz = np.vstack([xyz, [np.nan, np.nan, np.nan]])
    rng = np.append(rng, np.float32(np.nan))
    valid = np.isfinite(xyz).all(axis=1)
    paths = {
        "parquet": tmp_path / "plot1.parquet",
        "faces": tmp_path / "plot1.zarr",
        "pred": tmp_path / "pred" / "plot1.zarr",
        "scan": tmp_path / "scan.laz",
        "out": tmp_path / "labeled" / "plot1.laz",
    }
    _write_parquet(paths["parquet"], xyz, valid, rng=rng)
    _write_faces(paths["faces"], face, pixel, depth, faces=["px"], yaws=[0.0])
    _write_pred(paths["pred"], prob, faces=["px"], yaws=[0.0])
    src = _write_las(paths["scan"], 6)
    return paths, src, (face, pixel, rng, depth, prob, xyz)


def _label(paths, settings, out=None, **kw):
    """label_scan of the tiny scan's files (into ``paths["out"]`` or ``out``)."""
    return label_scan(paths["parquet"], paths["faces"], paths["pred"], paths["scan"],
                      out or paths["out"], settings, **kw)  # fmt: skip


@pytest.mark.parametrize("mode", ["pixel", "depth"])
def test_label_scan_end_to_end(tiny, mode):
    paths, src, arrays = tiny
    face, pixel, rng, depth, prob, xyz = arrays
    summary = _label(
        paths, ReprojectSettings(mode=mode, depth_tolerance=0.05, threshold=0.5, neighbours=1)
    )
    expect_p, expect_n = reproject_probabilities(
        face, pixel, rng, depth, prob, xyz=xyz, mode=mode, neighbours=1
    )
    got = laspy.read(str(paths["out"]))
    assert len(got.points) == 6
    for name in src.points.array.dtype.names:
        assert got.points.array[name].tobytes() == src.points.array[name].tobytes(), name
    assert got["stem_prob"].dtype == np.float32
    assert got["stem_label"].dtype == np.uint8 and got["n_views"].dtype == np.uint8
    np.testing.assert_array_equal(np.asarray(got["stem_prob"]), expect_p)
    np.testing.assert_array_equal(np.asarray(got["n_views"]), expect_n)
    np.testing.assert_array_equal(got["n_views"], [1, 1, 1, 0, 1, 0])
    label = np.asarray(got["stem_label"])
    np.testing.assert_array_equal(label, (np.nan_to_num(expect_p, nan=0) >= 0.5).astype(np.uint8))
    assert label[0] == 1 and label[3] == 0 and label[5] == 0  # unseen/invalid -> 0
    assert label[1] == (1 if mode == "pixel" else 0)  # the hidden point behind the stem pixel
    assert summary["n_points"] == 6 and summary["n_seen"] == 4
    assert summary["n_stem"] == int(label.sum())
    assert summary["n_hidden"] == (1 if mode == "depth" else 0)


def test_label_scan_threshold(tiny):
    paths, _, _ = tiny
    _label(
        paths, ReprojectSettings(mode="pixel", depth_tolerance=0.05, threshold=0.2, neighbours=8)
    )
    got = laspy.read(str(paths["out"]))
    np.testing.assert_array_equal(got["stem_label"], [1, 1, 1, 0, 1, 0])  # 0.2 >= 0.2


@pytest.mark.parametrize(
    "change,match",
    [
        ({"face_size": 4}, r"face_size differ \(faces: 2, predictions: 4\)"),
        ({"yaws": [45.0]}, r"yaw_offsets_deg differ"),
        ({"faces": ["nx"]}, r"faces differ"),
        ({"scan": "plot2"}, r"scan differ"),
    ],
)
def test_mismatched_stores_name_both_files(tiny, change, match):
    paths, _, arrays = tiny
    prob = arrays[4]
    kw = {"faces": ["px"], "yaws": [0.0], "scan": "plot1"} | change
    _write_pred(paths["pred"], prob, **kw)
    with pytest.raises(FormatError, match=match) as info:
        _label(
            paths,
            ReprojectSettings(mode="depth", depth_tolerance=0.05, threshold=0.5, neighbours=8),
        )
    assert str(paths["faces"]) in str(info.value) and str(paths["pred"]) in str(info.value)
    assert not paths["out"].exists()


def test_point_count_mismatches(tiny, tmp_path):
    paths, _, arrays = tiny
    kwargs = ReprojectSettings(mode="depth", depth_tolerance=0.05, threshold=0.5, neighbours=8)
    # a Parquet of another length than the faces store
    xyz = np.ones((7, 3))
    other = tmp_path / "other.parquet"
    _write_parquet(other, xyz, np.ones(7, bool))
    with pytest.raises(
        FormatError,
        match=r"plot1\.zarr: its per-point arrays have shape \(1, 6\) but the spherical Parquet .*other\.parquet has 7 points",
    ) as info:
        label_scan(other, paths["faces"], paths["pred"], paths["scan"], paths["out"], kwargs)
    assert str(other) in str(info.value) and str(paths["faces"]) in str(info.value)
    # a source scan of another length than the Parquet
    _write_las(paths["scan"], 9)
    with pytest.raises(FormatError, match=r"has 9 points but 6 values"):
        _label(paths, kwargs)
    assert not paths["out"].exists()


def test_missing_array_and_column(tiny, tmp_path):
    paths, _, _ = tiny
    kwargs = ReprojectSettings(mode="depth", depth_tolerance=0.05, threshold=0.5, neighbours=8)
    g = zarr.open_group(str(paths["pred"]), mode="w", zarr_format=3)
    g.attrs.update({"faces": ["px"]})
    with pytest.raises(
        FormatError,
        match=r"array\(s\) 'prob' missing .*expected a predictions store \(Zarr v3\) written by the 'infer' rule",
    ):
        _label(paths, kwargs)
    bad = tmp_path / "bad.parquet"
    pq.write_table(pa.table({"x": pa.array([1.0])}), str(bad))
    with pytest.raises(
        FormatError,
        match=r"bad\.parquet: column\(s\) range, y, z, valid missing \(found x\); expected the spherical Parquet",
    ):
        label_scan(bad, paths["faces"], paths["pred"], paths["scan"], paths["out"], kwargs)


def test_label_scan_unknown_mode(tiny):
    paths, _, _ = tiny
    with pytest.raises(ConfigError, match="pixel, depth"):
        _label(
            paths,
            ReprojectSettings(mode="paper", depth_tolerance=0.05, threshold=0.5, neighbours=8),
        )


# --------------------------------------------------------------------------- with the real cube map


def test_depth_mode_keeps_background_behind_a_stem_unlabelled(tmp_path):
    """A thin 'stem' at 5 m in front of a wall at 8 m, projected by cubeseg.projection.cubemap.

    The stem's pixels predict 0.9, the wall's 0.1. The paper's rule (pixel mode) labels wall
    points behind and beside the stem as stem (section 3.4); depth mode must not.
    """
    cubemap = pytest.importorskip("cubeseg.projection.cubemap")
    r = np.random.default_rng(5)
    n_stem, n_wall = 3000, 20000
    stem = np.column_stack(
        [np.full(n_stem, 5.0), r.uniform(-0.15, 0.15, n_stem), r.uniform(-1, 2, n_stem)]
    )
    wall = np.column_stack(
        [np.full(n_wall, 8.0), r.uniform(-3, 3, n_wall), r.uniform(-1.5, 3, n_wall)]
    )
    xyz = np.vstack([stem, wall])
    is_stem = np.r_[np.ones(n_stem, bool), np.zeros(n_wall, bool)]
    n = len(xyz)
    scan = tmp_path / "scan.laz"
    hdr = laspy.LasHeader(version="1.4", point_format=7)
    hdr.scales, hdr.offsets = np.array([0.001] * 3), np.zeros(3)
    las = laspy.LasData(hdr)
    las.x, las.y, las.z = xyz.T
    las.write(str(scan))
    back = laspy.read(str(scan))
    xyz = np.column_stack([back.x, back.y, back.z])
    sph, faces = tmp_path / "s.parquet", tmp_path / "s.zarr"
    _write_parquet(sph, np.asarray(xyz, dtype=np.float64), np.ones(n, bool))
    cubemap.write_faces(
        sph, faces, face_size=32, faces=["px", "py", "nx", "ny"], yaw_offsets_deg=[0, 45]
    )
    g = zarr.open_group(str(faces), mode="r")
    depth = g["depth"][...]
    prob = np.where(np.isnan(depth), np.nan, np.where(depth < 6.5, 0.9, 0.1)).astype(np.float32)
    pred = tmp_path / "p.zarr"
    _write_pred(pred, prob, faces=list(g.attrs["faces"]), yaws=list(g.attrs["yaw_offsets_deg"]))
    labels = {}
    for mode in ("pixel", "depth"):
        out = tmp_path / f"{mode}.laz"
        label_scan(
            sph,
            faces,
            pred,
            scan,
            out,
            ReprojectSettings(
                mode=mode,
                depth_tolerance=0.05,
                threshold=0.5,
                neighbours=8,
            ),
        )
        got = laspy.read(str(out))
        labels[mode] = np.asarray(got["stem_label"]).astype(bool)
        assert got["n_views"].min() >= 1
    assert labels["pixel"][is_stem].all() and labels["depth"][is_stem].all()
    assert labels["pixel"][~is_stem].sum() > 100  # the paper's bleeding onto the background
    assert labels["depth"][~is_stem].sum() == 0


def _write_ground(path, flags):
    """A ground Parquet of these ground flags (heights 0)."""
    table = pa.table(
        {"ground": flags, "height_m": np.zeros(len(flags), np.float32)}, schema=GROUND_SCHEMA
    )
    pq.write_table(table, path)


#: label_scan's settings of the ground tests: every pixel of probability 0.2 or more is stem.
_LOW = ReprojectSettings(mode="pixel", depth_tolerance=0.05, threshold=0.2, neighbours=8)


def test_ground_points_are_never_stem(tiny, tmp_path):
    """With a ground file, ground points get stem_label 0; stem_prob keeps the network's."""
    paths, _, _ = tiny
    ground = tmp_path / "ground.parquet"
    flags = np.array([True, False, False, False, False, False])
    _write_ground(ground, flags)
    plain = _label(paths, _LOW)
    before = laspy.read(str(paths["out"]))
    summary = _label(paths, _LOW, ground_parquet=ground)
    got = laspy.read(str(paths["out"]))
    np.testing.assert_array_equal(got["stem_label"], [0, 1, 1, 0, 1, 0])
    np.testing.assert_array_equal(np.asarray(got["stem_prob"]), np.asarray(before["stem_prob"]))
    assert summary["n_ground_unlabelled"] == 1 and summary["n_stem"] == plain["n_stem"] - 1
    _write_ground(ground, flags[:5])
    with pytest.raises(FormatError, match="out of step"):
        _label(paths, _LOW, tmp_path / "x.laz", ground_parquet=ground)
    assert not (tmp_path / "x.laz").exists()


def test_label_scan_writes_las_classes_with_its_ground(tiny, tmp_path):
    """reprojection.las_classes reaches the writer with the ground file's flags."""
    import las_independent

    paths, src, _ = tiny
    ground = tmp_path / "ground.parquet"
    _write_ground(ground, np.array([True, False, False, True, False, False]))
    _label(paths, replace(_LOW, las_classes={"enabled": True}), ground_parquet=ground)
    got = las_independent.read(paths["out"])
    label = got.points["stem_label"]
    np.testing.assert_array_equal(label, [0, 1, 1, 0, 1, 0])
    np.testing.assert_array_equal(got.classification(), [2, 64, 64, 2, 64, 1])
    np.testing.assert_array_equal(got.points["source_classification"], src.classification)
