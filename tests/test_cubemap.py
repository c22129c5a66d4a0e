"""Tests of the cube-map projection stage (cubeseg.projection.cubemap)."""

from __future__ import annotations

import importlib.util
import json
import math
import re
import warnings
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import zarr
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from PIL import Image
from spherical_fixtures import sphere_points, write_las

from cubeseg.errors import ConfigError, EmptyScanError, FormatError
from cubeseg.io.stores import open_faces
from cubeseg.projection.cubemap import (
    FACE_BASES,
    FACE_NAMES,
    PANORAMA_TILES,
    FaceRaster,
    project_to_faces,
    project_to_panorama,
    rasterize_nearest,
    write_faces,
)

REPO = Path(__file__).resolve().parents[1]
E57 = REPO / "tests" / "data" / "e57-pump" / "pumpAVisualReferenceImage.e57"

AXES = {
    "px": (1.0, 0.0, 0.0),
    "nx": (-1.0, 0.0, 0.0),
    "py": (0.0, 1.0, 0.0),
    "ny": (0.0, -1.0, 0.0),
    "pz": (0.0, 0.0, 1.0),
    "nz": (0.0, 0.0, -1.0),
}


def _proj(points, *, faces=FACE_NAMES, size=16, yaw=0.0, valid=None):
    p = np.atleast_2d(np.asarray(points, dtype=np.float64))
    if valid is None:
        valid = np.ones(len(p), dtype=bool)
    return project_to_faces(
        p[:, 0], p[:, 1], p[:, 2], valid, faces=faces, face_size=size, yaw_deg=yaw
    )


# ------------------------------------------------------------------ analytic cases


@pytest.mark.parametrize("size", [8, 9, 512])
@pytest.mark.parametrize("name", FACE_NAMES)
def test_axis_point_lands_on_centre_pixel(name, size):
    face, pixel = _proj([np.multiply(AXES[name], 7.5)], size=size)
    assert FACE_NAMES[face[0]] == name
    assert pixel[0] == (size // 2) * size + size // 2


@pytest.mark.parametrize("name", FACE_NAMES)
def test_corners_and_edges(name):
    s = 16
    fwd, right, up = (np.array(b, dtype=float) for b in FACE_BASES[name])
    e = 1 - 1e-9
    for sr, su, row, col in [
        (1, 1, 0, s - 1),
        (-1, 1, 0, 0),
        (1, -1, s - 1, s - 1),
        (-1, -1, s - 1, 0),
    ]:
        p = 3.0 * (fwd + sr * e * right + su * e * up)
        face, pixel = _proj([p], size=s)
        assert FACE_NAMES[face[0]] == name
        assert divmod(int(pixel[0]), s) == (row, col), (name, sr, su)
    # just right of the centre along "right" and just above along "up"
    face, pixel = _proj([fwd + 0.01 * right + 0.01 * up], size=s)
    assert divmod(int(pixel[0]), s) == (s // 2 - 1, s // 2)


def test_basis_is_right_handed_camera():
    for name, (fwd, right, up) in FACE_BASES.items():
        assert tuple(np.cross(fwd, up)) == tuple(right), name
        assert tuple(fwd) == AXES[name]
    assert FACE_BASES["px"][1] == (0, -1, 0)  # px: right = -y (BRIEF)
    assert FACE_BASES["pz"][2] == (1, 0, 0) and FACE_BASES["nz"][2] == (1, 0, 0)


@pytest.mark.parametrize(
    ("point", "name", "rowcol"),
    [
        ((1, 1, 0), "px", (8, 0)),  # |x| = |y|: x wins; u = -y/x = -1 -> col 0
        ((-1, 1, 0), "nx", (8, 15)),  # nx right = +y -> u = +1 -> last col
        ((1, -1, 0), "px", (8, 15)),
        ((1, 0, 1), "px", (0, 8)),  # |x| = |z|: x wins; v = 1 -> row 0
        ((1, 0, -1), "px", (15, 8)),
        ((0, 1, 1), "py", (0, 8)),  # |y| = |z|: y wins
        ((0, -1, -1), "ny", (15, 8)),
        ((-2, 2, 2), "nx", (0, 15)),  # three-way tie: x
        ((0.5, 0.0, 1.0), "pz", (4, 8)),  # pz: up = +x -> row above centre
        ((0.5, 0.0, -1.0), "nz", (4, 8)),  # nz: up = +x too
        ((0.0, 0.5, 1.0), "pz", (8, 12)),  # pz: right = +y
        ((0.0, 0.5, -1.0), "nz", (8, 4)),  # nz: right = -y
    ],
)
def test_ties_and_signs(point, name, rowcol):
    face, pixel = _proj([point], size=16)
    assert FACE_NAMES[face[0]] == name
    assert divmod(int(pixel[0]), 16) == rowcol


def test_invalid_unwritten_nonfinite_and_origin_get_minus_one():
    pts = [(1, 0, 0), (0, 0, 1), (np.nan, 0, 0), (0, 0, 0), (np.inf, 1, 0), (0, 1, 0)]
    valid = np.array([True, True, True, True, True, False])
    face, pixel = _proj(pts, faces=("py", "px"), valid=valid)
    assert face.dtype == np.int8 and pixel.dtype == np.int32
    assert face.tolist() == [1, -1, -1, -1, -1, -1]
    assert pixel[0] == 8 * 16 + 8 and (pixel[1:] == -1).all()


def test_bad_options_are_reported():
    with pytest.raises(ConfigError, match="unknown face.*valid faces are px, nx, py, ny, pz, nz"):
        _proj([(1, 0, 0)], faces=("px", "top"))
    with pytest.raises(ConfigError, match="twice"):
        _proj([(1, 0, 0)], faces=("px", "px"))
    with pytest.raises(ConfigError, match="face_size is 4"):
        _proj([(1, 0, 0)], size=4)


# ------------------------------------------------------------------ properties

finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(finite, finite, finite), min_size=1, max_size=50), st.integers(8, 64))
def test_every_valid_point_on_exactly_one_face(points, size):
    p = np.array(points)
    assume(np.all(np.abs(p).max(axis=1) > 0))
    face, pixel = _proj(p, size=size)
    assert ((face >= 0) & (face < 6)).all()
    assert ((pixel >= 0) & (pixel < size * size)).all()
    axis = np.argmax(np.abs(p), axis=1)  # first maximum, as the contract says
    sign = p[np.arange(len(p)), axis] < 0
    np.testing.assert_array_equal(face, 2 * axis + sign)
    # restricting the written faces only turns other faces into -1
    sub = ("ny", "px")
    f2, p2 = _proj(p, faces=sub, size=size)
    names = np.array(FACE_NAMES)[face]
    for i, nm in enumerate(names):
        if nm in sub:
            assert sub[f2[i]] == nm and p2[i] == pixel[i]
        else:
            assert f2[i] == -1 and p2[i] == -1


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from(FACE_NAMES),
    st.integers(8, 300),
    st.data(),
    st.floats(0.05, 500.0),
    st.floats(-720, 720, allow_nan=False),
)
def test_pixel_centre_ray_maps_back(name, size, data, dist, yaw):
    row = data.draw(st.integers(0, size - 1))
    col = data.draw(st.integers(0, size - 1))
    fwd, right, up = (np.array(b, dtype=float) for b in FACE_BASES[name])
    u = (col + 0.5) / size * 2 - 1
    v = 1 - (row + 0.5) / size * 2
    p = dist * (fwd + u * right + v * up)
    a = math.radians(yaw)  # the view looks along azimuth yaw: rotate the ray by +yaw
    c, s = math.cos(a), math.sin(a)
    q = (c * p[0] - s * p[1], s * p[0] + c * p[1], p[2])
    face, pixel = _proj([q], size=size, yaw=yaw)
    assert FACE_NAMES[face[0]] == name
    assert divmod(int(pixel[0]), size) == (row, col)


def _brute_nearest(face, pixel, rng, n_faces, size):
    best = {}
    for i, (f, px, r) in enumerate(zip(face, pixel, rng, strict=True)):
        if f < 0:
            continue
        key = (f, px)
        if key not in best or (r, i) < (rng[best[key]], best[key]):
            best[key] = i
    idx = np.full((n_faces, size * size), -1, dtype=np.int64)
    cnt = np.zeros((n_faces, size * size), dtype=np.uint32)
    for (f, px), i in best.items():
        idx[f, px] = i
    for f, px in zip(face, pixel, strict=True):
        if f >= 0:
            cnt[f, px] += 1
    return idx.reshape(n_faces, size, size), cnt.reshape(n_faces, size, size)


@settings(max_examples=150, deadline=None)
@given(st.integers(1, 300), st.integers(1, 3), st.integers(0, 10_000), st.data())
def test_nearest_point_wins_any_chunking(n, n_faces, seed, data):
    rng_ = np.random.default_rng(seed)
    size = 8
    face = rng_.integers(-1, n_faces, n).astype(np.int8)
    pixel = np.where(face >= 0, rng_.integers(0, 6, n), -1).astype(np.int32)  # many collisions
    rng = rng_.choice(np.array([1.0, 2.0, 2.5, 3.0], dtype=np.float32), n)  # many exact ties
    idx, cnt = rasterize_nearest(face, pixel, rng, n_faces=n_faces, face_size=size)
    bidx, bcnt = _brute_nearest(face, pixel, rng, n_faces, size)
    np.testing.assert_array_equal(idx, bidx)
    np.testing.assert_array_equal(cnt, bcnt)
    assert idx.dtype == np.int64 and cnt.dtype == np.uint32 and idx.shape == (n_faces, 8, 8)
    # incremental, in any chunking (including reversed chunk order)
    cuts = sorted(data.draw(st.lists(st.integers(0, n), max_size=4)))
    bounds = [0, *cuts, n]
    pieces = list(zip(bounds[:-1], bounds[1:], strict=True))
    if data.draw(st.booleans()):
        pieces = pieces[::-1]
    ras = FaceRaster(n_faces, size)
    for a, b in pieces:
        ras.add(face[a:b], pixel[a:b], rng[a:b], start=a)
    np.testing.assert_array_equal(ras.point_index, bidx)
    np.testing.assert_array_equal(ras.count, bcnt)
    d = ras.depth
    win = bidx >= 0
    np.testing.assert_array_equal(d[win], rng[bidx[win]])
    assert np.isnan(d[~win]).all()


def test_raster_rejects_mismatched_pixels():
    with pytest.raises(ValueError, match="pixel outside"):
        rasterize_nearest(
            np.array([0], np.int8), np.array([64], np.int32), np.ones(1, np.float32),
            n_faces=1, face_size=8,
        )  # fmt: skip


# ------------------------------------------------------------------ pinhole equivalence


def _look_at(forward, up_hint):
    f = np.asarray(forward, float)
    r = np.cross(f, up_hint)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)  # image y axis points down: right x down = forward (OpenCV)
    return np.stack([r, d, f])


PINHOLE_UP = {"px": (0, 0, 1), "nx": (0, 0, 1), "py": (0, 0, 1), "ny": (0, 0, 1),
              "pz": (1, 0, 0), "nz": (1, 0, 0)}  # fmt: skip


def _pinhole(points, name, size, mirror=False):
    R = _look_at(AXES[name], PINHOLE_UP[name])
    if mirror:
        R = R * np.array([[-1.0], [1.0], [1.0]])
    t = np.zeros((3, 1))
    K = np.array([[size / 2, 0, size / 2], [0, size / 2, size / 2], [0, 0, 1.0]])
    P = K @ np.hstack([R, t])
    h = P @ np.vstack([points.T, np.ones(len(points))])
    return h[0] / h[2], h[1] / h[2]  # (x = col coordinate, y = row coordinate)


@pytest.mark.parametrize("name", FACE_NAMES)
def test_matches_independent_pinhole_camera(name):
    size = 64
    rng = np.random.default_rng(FACE_NAMES.index(name))
    g = rng.uniform(-1, 1, (5000, 2))
    right, down, fwd = _look_at(AXES[name], PINHOLE_UP[name])
    up = -down
    pts = rng.uniform(0.5, 60, (5000, 1)) * (fwd + g[:, :1] * right + g[:, 1:] * up)
    face, pixel = _proj(pts, size=size)
    assert (np.array(FACE_NAMES)[face] == name).all()
    row, col = np.divmod(pixel, size)
    cx, cy = _pinhole(pts, name, size)
    clear = (np.abs(cx - np.round(cx)) > 1e-6) & (np.abs(cy - np.round(cy)) > 1e-6)
    np.testing.assert_array_equal(col[clear], np.floor(cx[clear]).astype(int))
    np.testing.assert_array_equal(row[clear], np.floor(cy[clear]).astype(int))
    # the comparison has teeth: a mirrored camera disagrees on most points
    mx, _ = _pinhole(pts, name, size, mirror=True)
    assert np.mean(col[clear] == np.floor(mx[clear]).astype(int)) < 0.1


def test_yaw_offset_45_degrees():
    s = 33  # odd: the axis ray passes through a pixel centre, not a pixel corner
    c = (s // 2) * s + s // 2
    az = np.radians([45.0, 135.0, -135.0, -45.0])
    pts = np.stack([np.cos(az), np.sin(az), np.zeros(4)], axis=1) * 10
    face, pixel = _proj(pts, faces=("px", "py", "nx", "ny"), size=s, yaw=45.0)
    assert face.tolist() == [0, 1, 2, 3] and (pixel == c).all()
    # at yaw 0 these directions are on face edges (|x| = |y| -> x faces), not centres
    exact = [(10.0, 10.0, 0.0), (-10.0, 10.0, 0.0), (-10.0, -10.0, 0.0), (10.0, -10.0, 0.0)]
    f0, _ = _proj(exact, faces=("px", "py", "nx", "ny"), size=s, yaw=0.0)
    assert f0.tolist() == [0, 2, 2, 0]
    # a yaw view equals projecting rotated points; 360 is the identity
    rng = np.random.default_rng(3)
    p = rng.normal(size=(2000, 3))
    a = math.radians(-45.0)
    rot = np.stack([p[:, 0] * math.cos(a) - p[:, 1] * math.sin(a),
                    p[:, 0] * math.sin(a) + p[:, 1] * math.cos(a), p[:, 2]], axis=1)  # fmt: skip
    f1, p1 = _proj(p, size=s, yaw=45.0)
    f2, p2 = _proj(rot, size=s)
    agree = (f1 == f2) & (p1 == p2)
    assert agree.mean() > 0.999
    np.testing.assert_array_equal(_proj(p, size=s, yaw=360.0)[1], _proj(p, size=s)[1])
    # quarter turns are exact: the px face of the 90 deg view is the py face of view 0
    for yaw, name in [(90.0, "py"), (180.0, "nx"), (-90.0, "ny"), (450.0, "py")]:
        fq, pq_ = _proj(p, faces=("px",), size=s, yaw=yaw)
        f0, p0 = _proj(p, faces=(name,), size=s)
        np.testing.assert_array_equal(fq, f0)
        np.testing.assert_array_equal(pq_, p0)


# ------------------------------------------------------------------ write_faces


def _write_parquet(path, *, n_side=120, gt=True, seed=0, all_invalid=False, drop=None):
    rng = np.random.default_rng(seed)
    az = np.linspace(-np.pi, np.pi, 2 * n_side, endpoint=False)
    el = np.radians(np.linspace(-60, 80, n_side))
    A, E = np.meshgrid(az, el, indexing="ij")
    A, E = A.ravel(), E.ravel()
    r = rng.uniform(1.0, 30.0, A.size)
    x = r * np.cos(E) * np.cos(A)
    y = r * np.cos(E) * np.sin(A)
    z = r * np.sin(E)
    valid = rng.random(A.size) > 0.05
    if all_invalid:
        valid[:] = False
    xi = np.where(valid, x, np.where(rng.random(A.size) < 0.5, np.nan, x))
    rr = np.sqrt(xi**2 + y**2 + z**2)
    cols = {
        "point_id": pa.array(np.arange(A.size, dtype=np.uint64)),
        "x": pa.array(xi),
        "y": pa.array(y),
        "z": pa.array(z),
        "range": pa.array(rr.astype(np.float32)),
        "azimuth": pa.array(np.arctan2(y, xi).astype(np.float32)),
        "polar": pa.array(np.arccos(z / rr).astype(np.float32)),
        "red": pa.array(rng.integers(0, 256, A.size, dtype=np.uint8)),
        "green": pa.array(rng.integers(0, 256, A.size, dtype=np.uint8)),
        "blue": pa.array(rng.integers(0, 256, A.size, dtype=np.uint8)),
        "intensity": pa.array(rng.random(A.size).astype(np.float32)),
        "valid": pa.array(valid),
    }
    if gt:
        cols["gt_label"] = pa.array((rng.random(A.size) < 0.2).astype(np.uint8))
        cols["tree_id"] = pa.array(rng.integers(0, 5, A.size, dtype=np.int32))
    if drop:
        cols.pop(drop)
    meta = {
        "cubeseg.scan": "plot7",
        "cubeseg.source": "x.laz",
        "cubeseg.source_sha256": "ab" * 32,
        "cubeseg.origin": json.dumps([0, 0, 0]),
        "cubeseg.yaw_deg": "0.0",
        "cubeseg.pose": "null",
        "cubeseg.color": "rgb",
        "cubeseg.n_points": str(A.size),
        "cubeseg.n_valid": str(int(valid.sum())),
        "cubeseg.version": "0.1.0",
    }
    table = pa.table(cols).replace_schema_metadata(meta)
    pq.write_table(table, path, row_group_size=5000)
    return table


def test_write_faces_store_contract(tmp_path):
    src = tmp_path / "plot7.parquet"
    table = _write_parquet(src)
    out = tmp_path / "faces" / "plot7.zarr"
    prev = tmp_path / "faces" / "plot7"
    faces = ("px", "py", "nx", "ny", "pz")
    yaws = (0, 45)
    S = 32
    summary = write_faces(
        src, out, preview_dir=prev, face_size=S, faces=faces, yaw_offsets_deg=yaws, chunk_size=7000
    )
    n = table.num_rows
    V, F = len(yaws), len(faces)
    g = zarr.open_group(str(out), mode="r")
    assert g.metadata.zarr_format == 3
    expect = {
        "rgb": ((V, F, S, S, 3), np.uint8), "depth": ((V, F, S, S), np.float32),
        "point_index": ((V, F, S, S), np.int64), "count": ((V, F, S, S), np.uint32),
        "point_face": ((V, n), np.int8), "point_pixel": ((V, n), np.int32),
        "gt_mask": ((V, F, S, S), np.uint8), "intensity": ((V, F, S, S), np.float32),
    }  # fmt: skip
    for name, (shape, dt) in expect.items():
        assert g[name].shape == shape and g[name].dtype == dt, name
    at = dict(g.attrs)
    assert at["faces"] == list(faces) and at["yaw_offsets_deg"] == [0.0, 45.0]
    assert at["face_size"] == S and at["scan"] == "plot7" and at["source_sha256"] == "ab" * 32
    assert "cubeseg_version" in at
    assert at["has_intensity"] is True and summary["has_intensity"] is True
    # no cubeseg.format and intensity in [0, 1): the values as stored
    assert at["intensity_scaling"] == {"rule": "unit", "offset": 0.0, "divisor": 1.0}
    assert g["intensity"].chunks == g["depth"].chunks == (1, 1, S, S)

    x, y, z = (table[c].to_numpy() for c in "xyz")
    valid = table["valid"].to_numpy(zero_copy_only=False)
    rng = table["range"].to_numpy()
    rgb_src = np.stack([table[c].to_numpy() for c in ("red", "green", "blue")], axis=1)
    gt_src = table["gt_label"].to_numpy()
    inten_src = table["intensity"].to_numpy()
    face_all, pixel_all = g["point_face"][:], g["point_pixel"][:]
    for v, yaw in enumerate(yaws):
        f_ref, p_ref = project_to_faces(x, y, z, valid, faces=faces, face_size=S, yaw_deg=yaw)
        np.testing.assert_array_equal(face_all[v], f_ref)
        np.testing.assert_array_equal(pixel_all[v], p_ref)
        idx, cnt = g["point_index"][v], g["count"][v]
        depth, rgb, gt, inten = g["depth"][v], g["rgb"][v], g["gt_mask"][v], g["intensity"][v]
        on = f_ref >= 0
        assert int(cnt.sum()) == int(on.sum()) == summary["points_on_faces"][v]
        assert not on[~valid].any()
        empty = idx < 0
        assert empty.any() and (~empty).any()
        assert (cnt[empty] == 0).all() and (cnt[~empty] > 0).all()
        assert np.isnan(depth[empty]).all() and (rgb[empty] == 0).all() and (gt[empty] == 0).all()
        assert np.isnan(inten[empty]).all()
        fi, ri, ci = np.nonzero(~empty)
        w = idx[fi, ri, ci]
        np.testing.assert_array_equal(f_ref[w], fi)  # winners' (face, pixel) agree
        np.testing.assert_array_equal(p_ref[w], ri * S + ci)
        np.testing.assert_array_equal(depth[fi, ri, ci], rng[w])
        np.testing.assert_array_equal(rgb[fi, ri, ci], rgb_src[w])
        np.testing.assert_array_equal(gt[fi, ri, ci], (gt_src[w] == 1).astype(np.uint8))
        np.testing.assert_array_equal(inten[fi, ri, ci], inten_src[w])
        # every point on a face is no nearer than its pixel's winner
        k = np.nonzero(on)[0]
        r_, c_ = np.divmod(p_ref[k], S)
        assert (rng[k] >= depth[f_ref[k], r_, c_]).all()
    assert summary["n_valid"] == int(valid.sum()) and summary["has_gt"]

    names = {p.name for p in prev.iterdir()}
    for v in range(V):
        for f in faces:
            assert {f"v{v}_{f}.png", f"v{v}_{f}_gt.png"} <= names
    assert "overview.png" in names
    im = np.asarray(Image.open(prev / "v1_py.png"))
    np.testing.assert_array_equal(im, g["rgb"][1, 1])
    assert not list(tmp_path.joinpath("faces").glob(".*.tmp"))


def test_write_faces_chunking_invariant_and_no_gt(tmp_path):
    src = tmp_path / "s.parquet"
    _write_parquet(src, n_side=60, gt=False, seed=4)
    a, b = tmp_path / "a.zarr", tmp_path / "b.zarr"
    write_faces(src, a, face_size=16, chunk_size=333)
    write_faces(src, b, face_size=16, chunk_size=1_000_000)
    ga, gb = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    assert "gt_mask" not in ga and ga.attrs["faces"] == ["px", "py", "nx", "ny"]
    assert ga.attrs["scan"] == "plot7"
    names = ("rgb", "depth", "point_index", "count", "point_face", "point_pixel", "intensity")
    for name in names:  # intensity: 333-point batches fill the pixels as one batch does
        np.testing.assert_array_equal(ga[name][:], gb[name][:])


def _winners(g, v):
    """(face, row, col) of the non-empty pixels of view ``v`` and their point indices."""
    idx = g["point_index"][v]
    fi, ri, ci = np.nonzero(idx >= 0)
    return (fi, ri, ci), idx[fi, ri, ci], idx < 0


def test_intensity_of_a_las_scan_is_its_nearest_points_over_65535(tmp_path):
    """A real LAZ through the spherical and cubemap stages, on all six faces and two views:
    each pixel holds its nearest point's LAS intensity / 65535, NaN where empty."""
    from cubeseg.projection.spherical import write_spherical

    n = 6000
    rng = np.random.default_rng(11)
    inten = rng.integers(0, 65536, n).astype(np.uint16)
    inten[:2] = (0, 65535)
    rgb = rng.integers(0, 256, (n, 3))
    laz = write_las(tmp_path / "t.laz", sphere_points(n, seed=5), rgb=rgb, intensity=inten)
    sph, out = tmp_path / "t.parquet", tmp_path / "t.zarr"
    write_spherical(laz, sph, scan_name="t", chunk_size=1000)
    S = 12  # small faces: many points share a pixel, so the nearest one must be picked
    s = write_faces(sph, out, face_size=S, faces=FACE_NAMES, yaw_offsets_deg=(0, 30),
                    chunk_size=700)  # fmt: skip
    g = open_faces(out, ("intensity", "point_index", "depth"))
    assert s["has_intensity"] and g.attrs["has_intensity"] is True
    assert g.attrs["intensity_scaling"] == {"rule": "las_uint16", "offset": 0.0,
                                            "divisor": 65535.0}  # fmt: skip
    assert g["intensity"].shape == (2, 6, S, S) and g["intensity"].dtype == np.float32
    t = pq.read_table(sph, columns=["range", "intensity"])
    np.testing.assert_array_equal(t["intensity"].to_numpy(), inten)  # Parquet row = LAS point
    rng_m = t["range"].to_numpy()
    for v in range(2):
        image = g["intensity"][v]
        pix, w, empty = _winners(g, v)
        assert empty.any() and (~empty).any()
        np.testing.assert_array_equal(g["depth"][v][pix], rng_m[w])  # the nearest point
        np.testing.assert_array_equal(image[pix], (inten[w] / 65535.0).astype(np.float32))
        assert np.isnan(image[empty]).all()
        assert image[pix].min() >= 0.0 and image[pix].max() <= 1.0
    # the top and bottom faces are filled too
    assert (g["point_index"][0][FACE_NAMES.index("pz")] >= 0).any()
    assert (g["point_index"][0][FACE_NAMES.index("nz")] >= 0).any()


def test_intensity_outside_unit_range_uses_the_scans_limits(tmp_path, caplog):
    src = tmp_path / "s.parquet"
    table = _write_parquet(src, n_side=40, gt=False, seed=6)
    raw = 500.0 + 3000.0 * table["intensity"].to_numpy()
    raw[~table["valid"].to_numpy(zero_copy_only=False)] = 1e6  # invalid: not in the limits
    raw = raw.astype(np.float32)
    i = table.schema.get_field_index("intensity")
    pq.write_table(table.set_column(i, "intensity", pa.array(raw)), src, row_group_size=900)
    out = tmp_path / "o.zarr"
    with caplog.at_level("WARNING", logger="cubeseg.projection.cubemap"):
        write_faces(src, out, face_size=16, faces=("px", "pz"), chunk_size=1000)
    assert "rule scan_range" in caplog.text
    g = open_faces(out, ("intensity",))
    valid = table["valid"].to_numpy(zero_copy_only=False)
    lo, hi = float(raw[valid].min()), float(raw[valid].max())
    assert g.attrs["intensity_scaling"] == {"rule": "scan_range", "offset": lo, "divisor": hi - lo}
    pix, w, empty = _winners(g, 0)
    want = np.clip((raw[w] - np.float32(lo)) / np.float32(hi - lo), 0, 1)
    np.testing.assert_array_equal(g["intensity"][0][pix], want)
    assert np.isnan(g["intensity"][0][empty]).all()


def test_scan_without_intensity_gets_no_intensity_array(tmp_path):
    src = tmp_path / "s.parquet"
    _write_parquet(src, n_side=30, drop="intensity")
    out = tmp_path / "o.zarr"
    s = write_faces(src, out, face_size=8, faces=("px", "pz", "nz"))
    g = zarr.open_group(str(out), mode="r")
    assert "intensity" not in g and not s["has_intensity"]
    assert g.attrs["has_intensity"] is False and "intensity_scaling" not in g.attrs
    assert "intensity" not in open_faces(out, ("rgb", "point_index", "depth"))
    with pytest.raises(
        FormatError,
        match=rf"^{re.escape(str(out))}: array 'intensity' missing: its scan has no intensity "
        r"\(the spherical Parquet had no 'intensity' column",
    ):
        open_faces(out, ("rgb", "intensity"))


def test_panorama_tiles_are_equal_angle_steps():
    """Equirectangular tiles: azimuth and elevation map linearly to columns and rows."""
    S = 90  # one pixel per degree
    az = np.radians([0.0, 10.0, -10.0, 90.0, 180.0, 270.0, 44.5, 0.0, 0.0, 0.0])
    el = np.radians([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 30.0, -44.5, 50.0])
    x, y, z = np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)
    face, pixel = project_to_panorama(x, y, z, np.ones(10, bool), face_size=S)
    row, col = np.divmod(pixel, S)
    assert face[:9].tolist() == [0, 0, 0, 1, 2, 3, 0, 0, 0] and face[9] == -1 and pixel[9] == -1
    assert row[0] == 45 and col[0] == 45  # the tile's centre
    assert col[1] == 35 and col[2] == 55  # azimuth falls to the right, as on the cube faces
    assert col[6] == 0 and row[7] == 15 and row[8] == 89
    np.testing.assert_array_equal(row[3:6], 45)
    # The yaw turns the tiles; an invalid point and the origin are on none.
    f2, _ = project_to_panorama(x[:1], y[:1], z[:1], np.ones(1, bool), face_size=S, yaw_deg=90)
    assert f2[0] == 3
    f3, _ = project_to_panorama(np.zeros(2), np.zeros(2), np.zeros(2), np.array([True, False]))
    assert (f3 == -1).all()


def test_written_faces_store_opens_in_xarray(tmp_path):
    """What the cubemap rule writes: consolidated, named dimensions, faces selectable by name."""
    xr = pytest.importorskip("xarray")
    src = tmp_path / "s.parquet"
    _write_parquet(src, n_side=60, seed=3)
    out = tmp_path / "f.zarr"
    write_faces(src, out, face_size=16, faces=("px", "ny"), yaw_offsets_deg=(0, 45))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds = xr.open_zarr(out)
    g = zarr.open_group(str(out), mode="r")
    assert g.metadata.consolidated_metadata is not None
    assert list(ds["face"].values) == ["px", "ny"]
    np.testing.assert_array_equal(ds["view"].values, [0.0, 45.0])
    np.testing.assert_array_equal(ds["rgb"].sel(face="ny", view=45.0).values, g["rgb"][1, 1])
    np.testing.assert_array_equal(ds["point_pixel"].values, g["point_pixel"][...])
    assert ds["depth"].dims == ("view", "face", "row", "col")


def test_write_faces_panorama_store(tmp_path):
    src = tmp_path / "s.parquet"
    table = _write_parquet(src, n_side=60, seed=5)
    out = tmp_path / "pan.zarr"
    summary = write_faces(src, out, face_size=16, faces=("px",), projection="panorama")
    g = zarr.open_group(str(out), mode="r")
    assert g.attrs["faces"] == list(PANORAMA_TILES) and g.attrs["projection"] == "panorama"
    assert g["rgb"].shape == (1, 4, 16, 16, 3) and "face_bases" not in g.attrs
    x, y, z = (table[c].to_numpy() for c in "xyz")
    valid = table["valid"].to_numpy(zero_copy_only=False)
    f_ref, p_ref = project_to_panorama(x, y, z, valid, face_size=16)
    np.testing.assert_array_equal(g["point_face"][0], f_ref)
    np.testing.assert_array_equal(g["point_pixel"][0], p_ref)
    assert summary["points_on_faces"] == [int((f_ref >= 0).sum())]
    with pytest.raises(ConfigError, match="projection 'fisheye'"):
        write_faces(src, tmp_path / "x.zarr", projection="fisheye")


def test_write_faces_errors_leave_no_output(tmp_path):
    src = tmp_path / "s.parquet"
    _write_parquet(src, n_side=20, drop="range")
    out = tmp_path / "o.zarr"
    with pytest.raises(
        FormatError, match=r"s\.parquet: column\(s\) range missing .*'spherical' rule"
    ):
        write_faces(src, out, face_size=8)
    _write_parquet(src, n_side=20, all_invalid=True)
    with pytest.raises(EmptyScanError, match="none of the 800 points is valid"):
        write_faces(src, out, preview_dir=tmp_path / "prev", face_size=8)
    with pytest.raises(ConfigError, match="unknown face"):
        write_faces(src, out, face_size=8, faces=["px", "up"])
    t = pq.read_table(src)
    pq.write_table(
        t.set_column(t.schema.get_field_index("red"), "red", t["red"].cast(pa.int16())), src
    )
    with pytest.raises(FormatError, match="column 'red' has type int16; expected uint8"):
        write_faces(src, out, face_size=8)
    (tmp_path / "bad.parquet").write_text("not parquet")
    with pytest.raises(FormatError, match="cannot be read as Parquet"):
        write_faces(tmp_path / "bad.parquet", out, face_size=8)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.parquet", "s.parquet"]


@pytest.mark.skipif(
    not E57.exists() or importlib.util.find_spec("cubeseg.projection.spherical") is None,
    reason="needs tests/data/e57-pump/ and cubeseg.projection.spherical",
)
def test_real_e57_scan(tmp_path):
    from cubeseg.projection.spherical import write_spherical

    sph = tmp_path / "pump.parquet"
    write_spherical(E57, sph, scan_name="pump")
    out, prev = tmp_path / "pump.zarr", tmp_path / "pump"
    s = write_faces(sph, out, preview_dir=prev, face_size=128, faces=FACE_NAMES)
    g = zarr.open_group(str(out), mode="r")
    t = pq.read_table(sph, columns=["valid", "range"])
    valid = t["valid"].to_numpy(zero_copy_only=False)
    assert s["n_points"] == t.num_rows == g["point_face"].shape[1]
    face = g["point_face"][0]
    np.testing.assert_array_equal(face >= 0, valid)  # all six faces: every valid point lands
    assert int(g["count"][:].sum()) == int(valid.sum())
    idx = g["point_index"][0]
    w = idx[idx >= 0]
    np.testing.assert_array_equal(g["depth"][0][idx >= 0], t["range"].to_numpy()[w])
    # E57 intensity 0..1: the values as stored
    assert g.attrs["intensity_scaling"]["rule"] == "unit"
    inten = pq.read_table(sph, columns=["intensity"])["intensity"].to_numpy()
    np.testing.assert_array_equal(g["intensity"][0][idx >= 0], inten[w])
    assert np.isnan(g["intensity"][0][idx < 0]).all()
    assert (prev / "overview.png").exists() and max(s["filled_fraction"][0]) > 0.2
