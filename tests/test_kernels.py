"""The per-point kernels (cubeseg.kernels) against plain numpy references, bit for bit.

Each kernel gets inputs with its edge cases (NaN, infinities, zero, face ties, negative
ranges, pixels out of range) and is compared with the numpy expressions it replaces.
"""

from __future__ import annotations

import math
import subprocess
import sys

import laspy
import numpy as np
import pytest

from cubeseg import kernels
from cubeseg.io.las import unpack_las
from cubeseg.projection.cubemap import FACE_NAMES, FaceRaster, project_to_faces, write_faces
from cubeseg.projection.spherical import cartesian_to_spherical, write_spherical


def write_las(path, *, x, y, z, point_format, rgb=None, intensity=None, extra=None):
    """A LAS/LAZ file (by extension) with optional colour, intensity and typed extra dims."""
    header = laspy.LasHeader(point_format=point_format, version="1.4")
    header.scales = [0.001] * 3
    header.offsets = [float(np.floor(v.min())) for v in (x, y, z)]
    extra = extra or {}
    if extra:
        header.add_extra_dims([laspy.ExtraBytesParams(k, v.dtype) for k, v in extra.items()])
    las = laspy.LasData(header)
    las.x, las.y, las.z = x, y, z
    if rgb is not None:
        las.red, las.green, las.blue = (np.asarray(c, dtype=np.uint16) for c in rgb)
    if intensity is not None:
        las.intensity = np.asarray(intensity, dtype=np.uint16)
    for k, v in extra.items():
        las[k] = v
    las.write(path)
    return path


@pytest.fixture
def threads():
    """Set the kernels' thread count for a test; the previous one is restored afterwards."""
    before = kernels.get_num_threads()
    yield kernels.set_num_threads
    kernels.set_num_threads(before)


def _points(n, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(3, n)) * rng.uniform(0.5, 40, size=n)
    # edge cases: axes, face corners and ties, origin, NaN, inf, tiny values
    special = np.array(
        [
            [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1],
            [1, 1, 0], [1, -1, 0], [-1, 1, 1], [1, 1, 1], [-1, -1, -1], [0, 1, 1],
            [0, 0, 0], [np.nan, 1, 0], [np.inf, 0, 0], [1, -np.inf, 0], [1e-300, 1e-300, 0],
            [3, 3, -3], [2, -2, 2], [-0.0, 0.0, 5],
        ],
        dtype=np.float64,
    ).T  # fmt: skip
    xyz[:, : special.shape[1]] = special
    valid = rng.random(n) > 0.05
    valid[: special.shape[1]] = True
    return xyz[0].copy(), xyz[1].copy(), xyz[2].copy(), valid


def numpy_assign(x, y, z, valid, faces, size, yaw_deg):
    """Face and pixel per point with numpy: the rules of docs/projection.md, vectorised."""
    if yaw_deg % 90.0 == 0.0:
        ca, sa = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[int(yaw_deg // 90.0) % 4]
    else:
        ca, sa = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    with np.errstate(invalid="ignore"):  # inf * 0
        xr, yr, zr = x * ca + y * sa, y * ca - x * sa, z
    ax, ay, az = np.abs(xr), np.abs(yr), np.abs(zr)
    isx = (ax >= ay) & (ax >= az)  # first maximum: x before y before z
    isy = ~isx & (ay >= az)
    full = np.where(isx, np.where(xr > 0, 0, 1), np.where(isy, np.where(yr > 0, 2, 3), 0))
    full = np.where(~isx & ~isy, np.where(zr > 0, 4, 5), full)
    m = np.where(isx, ax, np.where(isy, ay, az))
    face_of = np.full(6, -1, dtype=np.int8)
    for i, name in enumerate(faces):
        face_of[FACE_NAMES.index(name)] = i
    ok = valid & (m > 0) & (m < np.inf)
    ok &= face_of[full] >= 0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / m
        # (right, up) per face: px (-y, z), nx (y, z), py (x, z), ny (-x, z), pz (y, x), nz (-y, x)
        right = np.choose(full, [-yr, yr, xr, -xr, yr, -yr]) * inv
        up = np.choose(full, [zr, zr, zr, zr, xr, xr]) * inv
        col = np.clip(np.floor((right + 1.0) * 0.5 * size), 0, size - 1)
        row = np.clip(np.floor((1.0 - up) * 0.5 * size), 0, size - 1)
    face = np.where(ok, face_of[full], -1).astype(np.int8)
    pixel = np.where(ok, row * size + col, -1).astype(np.int32)
    return face, pixel


@pytest.mark.parametrize("yaw", [0.0, 45.0, 90.0, 17.3, -135.0])
@pytest.mark.parametrize(
    "faces", [("px", "py", "nx", "ny"), ("px", "nx", "py", "ny", "pz", "nz"), ("nz",)]
)
def test_assign_matches_numpy(threads, yaw, faces):
    x, y, z, valid = _points(200_003)
    ref_face, ref_pixel = numpy_assign(x, y, z, valid, faces, 97, yaw)
    for n in (1, 2):
        threads(n)
        face, pixel = project_to_faces(x, y, z, valid, faces=faces, face_size=97, yaw_deg=yaw)
        np.testing.assert_array_equal(face, ref_face)
        np.testing.assert_array_equal(pixel, ref_pixel)
        assert face.dtype == np.int8 and pixel.dtype == np.int32
    assert (face >= 0).sum() > 1000 and (pixel[face < 0] == -1).all()


def test_range_cos_matches_numpy():
    x, y, z, _ = _points(100_000, seed=3)
    r32 = np.empty(x.size, dtype=np.float32)
    cos_polar = np.empty(x.size, dtype=np.float64)
    kernels.range_cos(x, y, z, r32, cos_polar)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.sqrt(x * x + y * y + z * z)
        ref = np.clip(z / r, -1.0, 1.0)
    np.testing.assert_array_equal(r32, r.astype(np.float32))
    np.testing.assert_array_equal(cos_polar, ref)  # NaN where it is NaN
    assert np.isnan(cos_polar).any()
    _, _, polar = cartesian_to_spherical(x, y, z)
    with np.errstate(invalid="ignore"):
        np.testing.assert_array_equal(polar, np.arccos(ref).astype(np.float32))


def numpy_nearest(face, pixel, rng, n_faces, size, attrs, start=0):
    """Nearest point per pixel with numpy: smallest range, then lowest index; and counts.

    Ranges with the sign bit set (-0.0 too), infinite or NaN never enter an image.
    """
    npix = size * size
    ok = (face >= 0) & ~np.signbit(rng) & np.isfinite(rng)
    k = face[ok].astype(np.int64) * npix + pixel[ok]
    idx = np.flatnonzero(ok) + start
    order = np.lexsort((idx, rng[ok]))  # by range, then by index
    first = np.unique(k[order], return_index=True)[1]
    winner_k, winner = k[order][first], order[first]
    index = np.full(n_faces * npix, -1, dtype=np.int64)
    index[winner_k] = idx[winner]
    depth = np.full(n_faces * npix, np.nan, dtype=np.float32)
    depth[winner_k] = rng[ok][winner]
    dst = np.zeros((n_faces * npix, attrs.shape[1]), dtype=np.uint8)
    dst[winner_k] = attrs[ok][winner]
    count = np.bincount(k, minlength=n_faces * npix).astype(np.uint32)
    shape = (n_faces, size, size)
    return index.reshape(shape), depth.reshape(shape), count.reshape(shape), dst


def test_raster_and_finish_match_numpy(threads):
    x, y, z, valid = _points(300_000, seed=5)
    rng = np.random.default_rng(7)
    r = np.sqrt(x * x + y * y + z * z).astype(np.float32)
    r[rng.random(r.size) < 0.01] = -1.0  # negative ranges never enter an image
    r[:50] = np.float32(3.0)  # exact range ties: the lowest index wins
    r[60:70] = np.float32(-0.0)
    attrs = rng.integers(0, 256, size=(r.size, 4), dtype=np.uint8)
    face, pixel = project_to_faces(x, y, z, valid, face_size=64)
    ref = numpy_nearest(face, pixel, r, 4, 64, attrs)
    for n in (1, 2):
        threads(n)
        raster = FaceRaster(4, 64, 4)
        for lo in range(0, r.size, 70_000):  # several chunks, indices offset by start
            sl = slice(lo, lo + 70_000)
            raster.add(face[sl], pixel[sl], r[sl], start=lo, attributes=attrs[sl])
        idx, depth, count = raster.images()
        np.testing.assert_array_equal(idx, ref[0])
        np.testing.assert_array_equal(depth, ref[1])  # NaN where empty
        np.testing.assert_array_equal(count, ref[2])
        np.testing.assert_array_equal(raster.attributes.reshape(-1, 4), ref[3])
    assert (idx >= 0).mean() > 0.9


def test_raster_counts_pixels_out_of_range():
    face = np.zeros(1_000, dtype=np.int8)
    face[::7] = -1
    pixel = (np.arange(1_000, dtype=np.int32) % 300) - 20
    rbits = np.ones(1_000, dtype=np.float32).view(np.uint32)
    key = np.full(2 * 256, np.iinfo(np.uint64).max, dtype=np.uint64)
    count = np.zeros(2 * 256, dtype=np.uint32)
    src, dst = np.empty((1_000, 0), np.uint8), np.empty((2 * 256, 0), np.uint8)
    bad = kernels.raster(face, pixel, rbits, 0, 2, 16, key, count, src, dst)
    on_face = face == 0
    assert bad == int((on_face & ((pixel < 0) | (pixel >= 256))).sum())
    assert count.sum() == int((on_face & (pixel >= 0) & (pixel < 256)).sum())
    raster = FaceRaster(2, 16, 0)
    with pytest.raises(ValueError, match=r"pixel outside \[0, 256\)"):
        raster.add(face, pixel, np.ones(1_000, dtype=np.float32))


@pytest.mark.parametrize("fmt", [2, 3, 7, 8])
@pytest.mark.parametrize("gt_types", [("u1", "i4"), ("i2", "u8"), ("u4", "i1"), None])
def test_unpack_matches_laspy(tmp_path, fmt, gt_types):
    rng = np.random.default_rng(fmt)
    n = 5_000
    extra = {}
    if gt_types is not None:
        extra = {
            "gt_label": rng.integers(0, 3, n).astype(gt_types[0]),
            "tree_id": rng.integers(-1, 40, n).astype(gt_types[1]),
        }
    path = write_las(
        tmp_path / "s.laz",
        x=rng.uniform(-50, 50, n), y=rng.uniform(-50, 50, n), z=rng.uniform(-5, 30, n),
        rgb=rng.integers(0, 65536, (3, n)), intensity=rng.integers(0, 65536, n),
        point_format=fmt, extra=extra,
    )  # fmt: skip
    las = laspy.read(path)
    scales, offsets = np.asarray(las.header.scales), np.asarray(las.header.offsets)
    names = tuple(extra)
    out, peak = unpack_las(las.points, scales, offsets, rgb=True, intensity=True, extra=names)
    for axis in "xyz":  # laspy's scaling, bit for bit
        np.testing.assert_array_equal(out[axis], las[axis])
    for c, name in enumerate(("red", "green", "blue")):
        np.testing.assert_array_equal(out["rgb_bytes"][0, c], las[name] >> 8)
        np.testing.assert_array_equal(out["rgb_bytes"][1, c], las[name] & 0xFF)
    np.testing.assert_array_equal(out["intensity"], las.intensity.astype(np.float32))
    assert peak == max(int(las.red.max()), int(las.green.max()), int(las.blue.max()))
    for k in names:
        np.testing.assert_array_equal(out[k], np.asarray(las[k]).astype(out[k].dtype))


def test_unpack_without_colour_or_intensity(tmp_path):
    rng = np.random.default_rng(1)
    n = 1_000
    path = write_las(
        tmp_path / "s.las", x=rng.uniform(-5, 5, n), y=rng.uniform(-5, 5, n),
        z=rng.uniform(-5, 5, n), point_format=1,
    )  # fmt: skip
    las = laspy.read(path)
    sc, of = np.asarray(las.header.scales), np.asarray(las.header.offsets)
    out, peak = unpack_las(las.points, sc, of, rgb=False, intensity=False, extra=())
    assert sorted(out) == ["x", "y", "z"] and peak == 0
    np.testing.assert_array_equal(out["z"], las.z)


def test_both_stages_independent_of_the_thread_count(threads, tmp_path):
    """LAZ -> spherical Parquet -> faces Zarr: identical files with 1 and 2 threads."""
    import pyarrow.parquet as pq
    import zarr

    rng = np.random.default_rng(11)
    n = 150_000
    d = rng.normal(size=(3, n))
    d *= rng.uniform(1, 30, n) / np.linalg.norm(d, axis=0)
    laz = write_las(
        tmp_path / "scan.laz", x=d[0], y=d[1], z=d[2], point_format=7,
        rgb=rng.integers(0, 256, (3, n)) * 257, intensity=rng.integers(0, 65536, n),
        extra={"gt_label": rng.integers(0, 2, n).astype("u1"),
               "tree_id": rng.integers(0, 9, n).astype("i4")},
    )  # fmt: skip
    tables, stores = [], []
    for n_threads in (1, 2):
        threads(n_threads)
        sph = tmp_path / f"t{n_threads}.parquet"
        out = tmp_path / f"t{n_threads}.zarr"
        write_spherical(laz, sph, scan_name="s", chunk_size=40_000)
        write_faces(sph, out, face_size=48, yaw_offsets_deg=[0, 45], chunk_size=50_000)
        tables.append(pq.read_table(sph))
        stores.append(zarr.open_group(str(out), mode="r"))
    assert tables[1].equals(tables[0])
    assert sorted(stores[1].array_keys()) == sorted(stores[0].array_keys())
    for key in stores[0].array_keys():
        np.testing.assert_array_equal(stores[0][key][...], stores[1][key][...])


def test_the_thread_count_is_the_one_set_and_a_new_count_takes_effect():
    code = (
        "import numpy as np\n"
        "from cubeseg import kernels\n"
        "from cubeseg.projection.cubemap import project_to_faces\n"
        "kernels.set_num_threads(1)\n"
        "project_to_faces(np.ones(4), np.ones(4), np.ones(4), np.ones(4, bool))\n"
        "kernels.set_num_threads(0)\n"  # at least 1
        "print(kernels.get_num_threads())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["1"]


def test_a_buffer_of_the_wrong_size_raises_instead_of_writing_out_of_bounds():
    x = np.ones(10)
    with pytest.raises(ValueError, match="r32: expected 40 bytes"):
        kernels.range_cos(x, x, x, np.empty(9, np.float32), np.empty(10))
    key = np.full(4 * 16, np.iinfo(np.uint64).max, np.uint64)
    count = np.zeros(4 * 16, np.uint32)
    with pytest.raises(ValueError, match="key: expected"):
        kernels.finish(key[:-1], count, 4, 4, np.empty((4, 4, 4), np.int64),
                       np.empty((4, 4, 4), np.float32), np.empty((4, 4, 4), np.uint32))  # fmt: skip


def _gather_numpy(face, pixel, rng, prob, depth, factor, face_pixels, prob_sum, n_direct, n_views):
    """The numpy expressions ``gather`` replaces (reproject's per-view loop before it)."""
    idx = np.flatnonzero(face >= 0)
    flat = face[idx].astype(np.int64) * face_pixels + pixel[idx]
    pv = prob[flat]
    ok = np.isfinite(pv)
    if depth is not None:
        dv = depth[flat].astype(np.float64)
        dv *= factor
        ok &= rng[idx].astype(np.float64) <= dv
    n_views[idx] += 1
    sel = idx[ok]
    prob_sum[sel] += pv[ok]
    n_direct[sel] += 1


@pytest.mark.parametrize("n_threads", [1, 2, 3])
@pytest.mark.parametrize("use_depth", [True, False])
def test_gather_matches_numpy(use_depth, n_threads, threads):
    threads(n_threads)  # split by point ranges from 65,536 points
    rs = np.random.default_rng(5)
    n, n_faces, fp = 200_000, 3, 64
    face = rs.integers(-1, n_faces, n).astype(np.int8)
    pixel = np.where(face >= 0, rs.integers(0, fp, n), -1).astype(np.int32)
    prob = rs.random(n_faces * fp).astype(np.float32)
    prob[rs.random(prob.size) < 0.1] = np.nan  # empty pixels
    depth = (rs.random(n_faces * fp) * 20).astype(np.float32)
    depth[rs.random(depth.size) < 0.1] = np.nan
    rng = (depth[np.maximum(face, 0).astype(np.int64) * fp + np.maximum(pixel, 0)] * 1.05).astype(
        np.float64
    )
    rng[::7] = np.nextafter(rng[::7], np.inf)  # just beyond the tolerance: exact boundary cases
    rng[::11] = np.nan
    dep = depth if use_depth else None
    want = [np.full(n, 0.25), np.ones(n, np.uint8), np.full(n, 2, np.uint8)]
    got = [a.copy() for a in want]
    _gather_numpy(face, pixel, rng, prob, dep, 1.05, fp, *want)
    assert kernels.gather(face, pixel, rng, prob, dep, 1.05, fp, *got) == 0
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g, w)
    assert 0 < int(np.count_nonzero(got[1] > 1)) < int(np.count_nonzero(face >= 0))


def test_gather_counts_faces_and_pixels_out_of_range():
    face = np.array([0, 1, 2, -1, 0], np.int8)
    pixel = np.array([3, 0, 0, -1, 4], np.int32)  # face 2 and pixel 4 are outside 2 faces of 4
    out = [np.zeros(5), np.zeros(5, np.uint8), np.zeros(5, np.uint8)]
    prob = np.full(8, 0.5, np.float32)
    assert kernels.gather(face, pixel, np.zeros(5), prob, None, 1.0, 4, *out) == 2
    assert out[2].tolist() == [1, 1, 0, 0, 0]
    with pytest.raises(ValueError, match="prob_sum: expected"):
        kernels.gather(face, pixel, np.zeros(5), prob, None, 1.0, 4, np.zeros(4), *out[1:])


@pytest.mark.parametrize("n_threads", [1, 2])
def test_copy_columns_matches_numpy(threads, n_threads):
    threads(n_threads)  # split by rows from 65,536 rows
    rng = np.random.default_rng(11)
    n = 70_001
    src = rng.integers(0, 256, (n, 41), dtype=np.uint8)
    dst = rng.integers(0, 256, (n, 23), dtype=np.uint8)
    want = dst.copy()
    want[:, 3] = src[:, 15] & 0x30
    want[:, 7:11] = src[:, 0:4]
    values = rng.random(n).astype(np.float32)
    want[:, 12:16] = values.view(np.uint8).reshape(-1, 4)
    # a 1-D array is (n, itemsize)
    kernels.copy_columns(
        dst, [(3, src, 15, 1, 0x30), (7, src, 0, 4, 0xFF), (12, values, 0, 4, 0xFF)]
    )
    np.testing.assert_array_equal(dst, want)
    with pytest.raises(ValueError, match="bad width, stride or offset"):
        kernels.copy_columns(dst, [(20, src, 0, 4, 0xFF)])  # past the end of each row
    with pytest.raises(ValueError, match="rows"):
        kernels.copy_columns(dst[:10], [(0, src, 0, 1, 0xFF)])
    with pytest.raises(ValueError, match="contiguous"):
        kernels.copy_columns(dst, [(0, src[:, ::2], 0, 1, 0xFF)])
    np.testing.assert_array_equal(dst, want)  # a refused call wrote nothing


def test_record_stats_matches_numpy():
    rng = np.random.default_rng(12)
    rec = rng.integers(0, 256, (7003, 30), dtype=np.uint8)
    rec[5, 0:4] = np.array([np.iinfo(np.int32).min], np.int32).view(np.uint8)
    rec[6, 4:8] = np.array([np.iinfo(np.int32).max], np.int32).view(np.uint8)
    got = kernels.record_stats(rec)
    xyz = rec[:, :12].copy().view(np.int32)
    want = np.r_[
        np.column_stack([xyz.min(axis=0), xyz.max(axis=0)]).ravel(),
        np.bincount(rec[:, 14] & 0x0F, minlength=16),
        rec[:, 16].min(),
        rec[:, 16].max(),
    ]
    np.testing.assert_array_equal(got, want)
    assert got[0] == np.iinfo(np.int32).min and got[3] == np.iinfo(np.int32).max


def _brute_knn(pts: np.ndarray, q: np.ndarray, k: int) -> np.ndarray:
    out = []
    for row in q:  # one query at a time: (n, 3) temporaries
        d = row - pts
        dist = np.sqrt((d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2])
        out.append(np.sort(dist)[:k])
    return np.array(out)


@pytest.mark.parametrize("n_threads", [1, 2, 3])
@pytest.mark.parametrize("leaf", [1, 16])
def test_kdtree_is_exact(threads, n_threads, leaf):
    """Random, quantised (ties) and duplicated points; distances equal brute force's bit
    for bit, indices point at points at those distances."""
    threads(n_threads)  # built in parts from 65,536 points
    rng = np.random.default_rng(21)
    pts = np.round(rng.normal(0, 3, (70_000, 3)) / 0.01) * 0.01  # LAS-like quantised
    pts[:500] = pts[500:1000]  # duplicates
    pts[1000:1100, 2] = 7.0  # a flat patch
    q = np.round(rng.normal(0, 3, (300, 3)) / 0.01) * 0.01
    q[:100] = pts[:100]  # queries on points
    tree = kernels.KDTree(pts, leafsize=leaf)
    brute = _brute_knn(pts, q, 40)
    for k in (1, 9, 40):
        dist, idx = tree.query(q, k)
        want = brute[:, :k]
        np.testing.assert_array_equal(dist, want)
        d = q[:, None, :] - pts[idx]
        again = np.sqrt((d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]) + d[..., 2] * d[..., 2])
        np.testing.assert_array_equal(again, dist)
        assert all(len(set(row)) == k for row in idx[:50])  # no point twice


def test_kdtree_small_and_bad_inputs():
    pts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0]])
    tree = kernels.KDTree(pts)
    dist, idx = tree.query(np.array([[0.9, 0, 0]]), 3)
    np.testing.assert_array_equal(idx, [[1, 0, 2]])
    np.testing.assert_allclose(dist[0], [0.1, 0.9, np.hypot(0.9, 2)])
    with pytest.raises(ValueError, match="1 <= k <= 3"):
        tree.query(np.zeros((1, 3)), 4)
    with pytest.raises(ValueError, match=r"\(n >= 1, 3\)"):
        kernels.KDTree(np.zeros((0, 3)))
    d0, i0 = tree.query(np.zeros((0, 3)), 2)
    assert d0.shape == (0, 2) and i0.shape == (0, 2)
