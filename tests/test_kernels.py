"""The C kernels (cubeseg._ckernels) against their numba fallback, bit for bit.

Every stage test elsewhere runs on the default (C) kernels; here each kernel gets the same
inputs in both implementations, edge cases included (NaN, infinities, zero, face ties,
negative ranges, pixels out of range), and the whole cubemap stage is run with each.
"""

from __future__ import annotations

import os
import signal
import time

import laspy
import numpy as np
import pytest

from cubeseg import _kernels
from cubeseg.errors import ConfigError
from cubeseg.io.readers import _unpack_las
from cubeseg.projection.cubemap import FaceRaster, project_to_faces, write_faces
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
def backend():
    """Run a block with a given backend and restore the default afterwards."""
    before, threads = _kernels.backend(), _kernels.get_num_threads()

    def use(name: str, threads_: int | None = None) -> None:
        _kernels.use(name)
        if threads_ is not None:
            _kernels.set_num_threads(threads_)

    yield use
    _kernels.use(before)
    _kernels.set_num_threads(threads)


def both(backend, fn, *, threads=(1, 2)):
    """fn() under numba and under C with each thread count; returns the list of results."""
    out = []
    backend("numba")
    out.append(fn())
    for t in threads:
        backend("c", t)
        out.append(fn())
    return out


def assert_same(results):
    ref = results[0]
    for other in results[1:]:
        if isinstance(ref, tuple):
            for a, b in zip(ref, other, strict=True):
                np.testing.assert_array_equal(a, b)
                assert a.dtype == b.dtype
        else:
            np.testing.assert_array_equal(ref, other)


def test_c_extension_is_built_and_default():
    """The install step builds the extension (CI's fresh clone shows that it compiles)."""
    if os.environ.get("CUBESEG_KERNELS", "auto") == "numba":
        pytest.skip("CUBESEG_KERNELS=numba")
    assert _kernels._c is not None, "cubeseg._ckernels was not built; see setup.py"
    assert _kernels.backend() == "c"


def test_use_rejects_unknown_and_missing_extension(backend, monkeypatch):
    with pytest.raises(ConfigError, match="expected one of auto, c, numba"):
        _kernels.use("fortran")
    monkeypatch.setattr(_kernels, "_c", None)
    with pytest.raises(ConfigError, match="not built.*CUBESEG_KERNELS=numba"):
        _kernels.use("c")
    assert _kernels.use("auto") == "numba"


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


@pytest.mark.parametrize("yaw", [0.0, 45.0, 90.0, 17.3, -135.0])
@pytest.mark.parametrize(
    "faces", [("px", "py", "nx", "ny"), ("px", "nx", "py", "ny", "pz", "nz"), ("nz",)]
)
def test_assign_same_in_both(backend, yaw, faces):
    x, y, z, valid = _points(200_003)
    res = both(
        backend, lambda: project_to_faces(x, y, z, valid, faces=faces, face_size=97, yaw_deg=yaw)
    )
    assert_same(res)
    face, pixel = res[0]
    assert (face >= 0).sum() > 1000 and (pixel[face < 0] == -1).all()


def test_range_cos_same_in_both(backend):
    x, y, z, _ = _points(100_000, seed=3)
    assert_same(both(backend, lambda: cartesian_to_spherical(x, y, z), threads=(1,)))


def test_raster_same_in_both(backend):
    x, y, z, valid = _points(300_000, seed=5)
    rng = np.random.default_rng(7)
    r = np.sqrt(x * x + y * y + z * z).astype(np.float32)
    r[rng.random(r.size) < 0.01] = -1.0  # negative ranges never enter an image
    r[:50] = np.float32(3.0)  # exact range ties: the lowest index wins
    attrs = rng.integers(0, 256, size=(r.size, 4), dtype=np.uint8)
    face, pixel = project_to_faces(x, y, z, valid, face_size=64)

    def run():
        raster = FaceRaster(4, 64, 4)
        for lo in range(0, r.size, 70_000):  # several chunks, indices offset by start
            sl = slice(lo, lo + 70_000)
            raster.add(face[sl], pixel[sl], r[sl], start=lo, attributes=attrs[sl])
        return (*raster.images(), raster.attributes)

    res = both(backend, run)
    assert_same(res)
    idx = res[0][0]
    assert (idx >= 0).mean() > 0.9


def test_raster_without_attributes_and_bad_pixels(backend):
    face = np.zeros(100_000, dtype=np.int8)
    pixel = np.arange(100_000, dtype=np.int32) % 300
    rng = np.ones(100_000, dtype=np.float32)
    for name in ("numba", "c"):
        backend(name, 2)
        raster = FaceRaster(2, 16, 0)
        with pytest.raises(ValueError, match=r"pixel outside \[0, 256\)"):
            raster.add(face, pixel, rng)


def test_c_kernels_check_buffer_sizes(backend):
    """A wrong call raises instead of reading or writing out of bounds."""
    from cubeseg import _ckernels

    x = np.zeros(10)
    with pytest.raises(ValueError, match="r32: expected 40 bytes"):
        _ckernels.range_cos(x, x, x, np.zeros(9, np.float32), x)
    with pytest.raises(ValueError, match="bad range"):
        _ckernels.assign(
            x, x, x, np.ones(10, np.uint8), 1.0, 0.0, np.zeros(6, np.int8), 8,
            np.empty(10, np.int8), np.empty(10, np.int32), 0, 11,
        )  # fmt: skip
    with pytest.raises(ValueError, match="key: expected"):
        _ckernels.raster(
            np.zeros(10, np.int8), np.zeros(10, np.int32), np.zeros(10, np.uint32), 0, 1, 8,
            np.zeros(63, np.uint64), np.zeros(64, np.uint32), np.zeros((10, 0), np.uint8), 0,
            np.zeros((64, 0), np.uint8), 0, 1,
        )  # fmt: skip
    with pytest.raises(ValueError, match="expected an integer buffer"):
        _ckernels.unpack(
            np.zeros(4, np.float32), *([np.zeros(0, np.int32)] * 2), np.ones(3), np.zeros(3),
            *([np.zeros(0, np.uint16)] * 6), *([np.zeros(4)] * 3), np.zeros((3, 0), np.uint16),
            np.zeros(0, np.float32), np.zeros(0, np.uint8), np.zeros(0, np.int32),
        )  # fmt: skip


@pytest.mark.parametrize("fmt", [2, 3, 7, 8])
@pytest.mark.parametrize("gt_types", [("u1", "i4"), ("i2", "u8"), ("u4", "i1"), None])
def test_unpack_same_in_both(backend, tmp_path, fmt, gt_types):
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

    def run():
        out, peak = _unpack_las(las.points, scales, offsets, rgb=True, intensity=True, extra=names)
        return (*(out[k] for k in sorted(out)), np.array(peak))

    res = both(backend, run, threads=(1,))
    assert_same(res)
    out, peak = _unpack_las(las.points, scales, offsets, rgb=True, intensity=True, extra=names)
    np.testing.assert_array_equal(out["x"], las.x)  # laspy's scaling, bit for bit
    for c, name in enumerate(("red", "green", "blue")):
        np.testing.assert_array_equal(out["rgb_bytes"][0, c], las[name] >> 8)
        np.testing.assert_array_equal(out["rgb_bytes"][1, c], las[name] & 0xFF)
    assert peak == max(int(las.red.max()), int(las.green.max()), int(las.blue.max()))
    for k in names:
        np.testing.assert_array_equal(out[k], np.asarray(las[k]).astype(out[k].dtype))


def test_unpack_without_colour_or_intensity(backend, tmp_path):
    rng = np.random.default_rng(1)
    n = 1_000
    path = write_las(
        tmp_path / "s.las", x=rng.uniform(-5, 5, n), y=rng.uniform(-5, 5, n),
        z=rng.uniform(-5, 5, n), point_format=1,
    )  # fmt: skip
    las = laspy.read(path)
    sc, of = np.asarray(las.header.scales), np.asarray(las.header.offsets)
    res = both(
        backend,
        lambda: _unpack_las(las.points, sc, of, rgb=False, intensity=False, extra=())[0]["z"],
        threads=(1,),
    )
    assert_same(res)
    np.testing.assert_array_equal(res[1], las.z)


def test_both_stages_same_in_both(backend, tmp_path):
    """LAZ -> spherical Parquet -> faces Zarr: identical files under either kernels."""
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
    for name, threads in (("numba", 2), ("c", 1), ("c", 2)):
        backend(name, threads)
        sph = tmp_path / f"{name}{threads}.parquet"
        out = tmp_path / f"{name}{threads}.zarr"
        write_spherical(laz, sph, scan_name="s", chunk_size=40_000)
        write_faces(sph, out, face_size=48, yaw_offsets_deg=[0, 45], chunk_size=50_000)
        tables.append(pq.read_table(sph))
        stores.append(zarr.open_group(str(out), mode="r"))
    for table, store in zip(tables[1:], stores[1:], strict=True):
        assert table.equals(tables[0])
        assert sorted(store.array_keys()) == sorted(stores[0].array_keys())
        for key in stores[0].array_keys():
            np.testing.assert_array_equal(stores[0][key][...], store[key][...])


def test_thread_pool_resized_and_reset_after_fork(backend):
    """set_num_threads takes effect at once; a forked child does not reuse dead threads."""
    x, y, z, valid = _points(200_000, seed=2)
    backend("c", 2)
    ref = project_to_faces(x, y, z, valid)
    assert _kernels._state["pool"] is not None
    _kernels.set_num_threads(1)
    assert _kernels._state["pool"] is None
    _kernels.set_num_threads(2)
    project_to_faces(x, y, z, valid)
    pid = os.fork()
    if pid == 0:  # pragma: no cover - the child reports through its exit status
        try:
            face, pixel = project_to_faces(x, y, z, valid)
            os._exit(0 if np.array_equal(face, ref[0]) and np.array_equal(pixel, ref[1]) else 1)
        except BaseException:
            os._exit(2)
    deadline = time.monotonic() + 60
    while (done := os.waitpid(pid, os.WNOHANG))[0] == 0:
        if time.monotonic() > deadline:  # a child waiting on the parent's dead threads
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            pytest.fail("the forked child hung in the kernels' thread pool")
        time.sleep(0.05)
    assert os.waitstatus_to_exitcode(done[1]) == 0


@pytest.mark.parametrize(
    ("value", "expected"), [("numba", "numba"), ("auto", "c"), ("", "c"), (" C ", "c")]
)
def test_environment_variable_selects_the_kernels(value, expected):
    import subprocess
    import sys

    env = {**os.environ, "CUBESEG_KERNELS": value}
    code = "from cubeseg import _kernels; print(_kernels.backend())"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == expected


def test_environment_variable_rejects_unknown_value():
    import subprocess
    import sys

    env = {**os.environ, "CUBESEG_KERNELS": "fortran"}
    out = subprocess.run(
        [sys.executable, "-c", "import cubeseg.projection.cubemap"],
        env=env,
        capture_output=True,
        text=True,
    )
    assert out.returncode != 0
    assert "CUBESEG_KERNELS is 'fortran'; expected one of auto, c, numba" in out.stderr


def test_numba_fallback_gets_the_thread_count_set_before_its_first_use():
    import subprocess
    import sys

    code = (
        "import numpy as np, sys\n"
        "from cubeseg import _kernels\n"
        "from cubeseg.projection.cubemap import project_to_faces\n"
        "_kernels.set_num_threads(1)\n"
        "assert 'numba' not in sys.modules\n"
        "project_to_faces(np.ones(4), np.ones(4), np.ones(4), np.ones(4, bool))\n"
        "import numba\n"
        "print(_kernels.backend(), numba.get_num_threads())\n"
    )
    env = {**os.environ, "CUBESEG_KERNELS": "numba"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["numba", "1"]
