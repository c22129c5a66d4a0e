"""LAZ decompression in a worker process (cubeseg.io.lazworker) and the one-pass record unpacking.

Every test compares the worker's path with laspy's own reading of the same real LAZ file.
"""

from __future__ import annotations

import os
import signal

import laspy
import numpy as np
import pyarrow.parquet as pq
import pytest
from spherical_fixtures import sphere_points, write_las

from cubeseg.errors import ScanReadError
from cubeseg.io import lazworker as _lazworker
from cubeseg.io.source import open_scan
from cubeseg.projection.spherical import write_spherical

pytestmark = pytest.mark.skipif(not _lazworker.available(), reason="the worker needs POSIX")

N = 5_500


def _collect(source) -> dict[str, np.ndarray]:
    parts = list(source.chunks(frame="scanner"))
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _rich_laz(path, n=N, rgb16=True):
    """A LAZ (point format 7) with colour, intensity, ground truth and other fields set."""
    xyz = sphere_points(n, seed=3)
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 256, size=(n, 3)) * (257 if rgb16 else 1)
    return write_las(path, xyz, rgb=rgb, intensity=rng.integers(0, 65535, n), gt=True)


def _own_processes() -> set[int]:
    """Live child processes of this one (Linux /proc)."""
    if not os.path.isdir("/proc/self"):
        pytest.skip("needs /proc")
    kids = set()
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as fh:
                    fields = fh.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == os.getpid() and fields[0] != "Z":
                kids.add(int(entry))
    return kids


def _write(monkeypatch, path, out, worker: bool, **kw):
    """write_spherical with the LAZ worker forced on or off."""
    import cubeseg.projection.spherical as sph

    orig = sph.open_scan
    monkeypatch.setattr(sph, "open_scan", lambda *a, **k: orig(*a, laz_worker=worker, **k))
    try:
        write_spherical(path, out, scan_name="scan", **kw)
    finally:
        monkeypatch.setattr(sph, "open_scan", orig)
    return pq.read_table(out)


@pytest.mark.parametrize("rgb16", [True, False])
def test_worker_chunks_equal_in_process_chunks(tmp_path, rgb16):
    path = _rich_laz(tmp_path / "a.laz", rgb16=rgb16)
    a = _collect(open_scan(path, chunk_size=1000, laz_worker=True))
    b = _collect(open_scan(path, chunk_size=1000, laz_worker=False))
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # and both equal laspy's own full read (x, y, z scaled bit for bit as laspy does)
    las = laspy.read(path)
    for k in ("x", "y", "z"):
        np.testing.assert_array_equal(a[k], np.asarray(las[k]))
    shift = 8 if rgb16 else 0
    np.testing.assert_array_equal(a["red"], np.asarray(las.red) >> shift)
    np.testing.assert_array_equal(a["intensity"], np.asarray(las.intensity, dtype=np.float32))
    np.testing.assert_array_equal(a["gt_label"], np.asarray(las.gt_label))
    np.testing.assert_array_equal(a["tree_id"], np.asarray(las.tree_id))


def test_worker_parquet_identical_and_automatic_choice(tmp_path, monkeypatch):
    """write_spherical gives the same file content with and without the worker."""
    path = _rich_laz(tmp_path / "a.laz")
    on = _write(monkeypatch, path, tmp_path / "on.parquet", True, chunk_size=700)
    off = _write(monkeypatch, path, tmp_path / "off.parquet", False, chunk_size=700)
    assert on.equals(off) and on.num_rows == N
    assert on.schema.metadata == off.schema.metadata
    # automatic (None): the worker for compressed files of more than two chunks
    before = _own_processes()
    it = open_scan(path, chunk_size=1000).chunks()
    next(it)
    assert len(_own_processes() - before) == 1
    it.close()
    it = open_scan(path, chunk_size=N // 2).chunks()
    next(it)
    assert _own_processes() - before == set()
    it.close()


@pytest.mark.parametrize("point_format", [2, 3])
def test_legacy_point_formats_through_the_worker(tmp_path, point_format):
    """LAS 1.2-style formats (no layered compression: the selection does not apply)."""
    xyz = sphere_points(3000, seed=7)
    rgb = np.random.default_rng(8).integers(0, 65536, size=(3000, 3))
    header = laspy.LasHeader(point_format=point_format, version="1.2")
    header.scales = [0.001] * 3
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz.T
    las.red, las.green, las.blue = (rgb[:, i].astype(np.uint16) for i in range(3))
    las.intensity = np.arange(3000, dtype=np.uint16)
    path = tmp_path / f"pf{point_format}.laz"
    las.write(path, laz_backend=laspy.LazBackend.Lazrs)
    a = _collect(open_scan(path, chunk_size=400, laz_worker=True))
    b = _collect(open_scan(path, chunk_size=400, laz_worker=False))
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    np.testing.assert_array_equal(a["green"], rgb[:, 1] >> 8)
    np.testing.assert_array_equal(a["z"], np.asarray(laspy.read(path).z))


def test_colour_depth_restart_through_the_worker(tmp_path, monkeypatch):
    """8-bit-looking first chunks, 16-bit later: the optimistic guess restarts, same result."""
    n = 4000
    xyz = sphere_points(n, seed=5)
    rgb = np.full((n, 3), 200, dtype=np.int64)
    rgb[3500:] = 60_000  # only the last chunk reveals 16-bit colour
    path = write_las(tmp_path / "late16.laz", xyz, rgb=rgb, gt=True)
    on = _write(monkeypatch, path, tmp_path / "on.parquet", True, chunk_size=500)
    off = _write(monkeypatch, path, tmp_path / "off.parquet", False, chunk_size=500)
    assert on.equals(off)
    red = on.column("red").to_numpy()
    np.testing.assert_array_equal(red[:3500], 0)  # 200 >> 8
    np.testing.assert_array_equal(red[3500:], 60_000 >> 8)


def test_truncated_laz_through_the_worker(tmp_path):
    full = _rich_laz(tmp_path / "full.laz", n=20_000)
    cut = tmp_path / "cut.laz"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    out = tmp_path / "cut.parquet"
    with pytest.raises(ScanReadError, match=r"cut\.laz"):
        write_spherical(cut, out, scan_name="cut", chunk_size=1000)
    assert not out.exists()
    assert not list(tmp_path.glob("*.parquet*"))


def test_stopping_early_ends_the_worker(tmp_path):
    path = _rich_laz(tmp_path / "a.laz")
    before = _own_processes()
    src = open_scan(path, chunk_size=500, laz_worker=True)
    it = src.chunks()
    first = next(it)
    assert len(first["x"]) == 500
    assert len(_own_processes() - before) == 1  # the worker runs
    it.close()  # the consumer stops after one chunk
    assert _own_processes() - before == set()


def test_killed_worker_is_a_read_error(tmp_path):
    path = _rich_laz(tmp_path / "a.laz", n=20_000)
    before = _own_processes()
    src = open_scan(path, chunk_size=1000, laz_worker=True)
    it = src.chunks()
    next(it)
    (pid,) = _own_processes() - before
    os.kill(pid, signal.SIGKILL)
    with pytest.raises(ScanReadError, match=r"a\.laz: .*worker process was killed by signal 9"):
        list(it)


def test_worker_that_cannot_start_falls_back_to_this_process(tmp_path, monkeypatch, caplog):
    path = _rich_laz(tmp_path / "a.laz")

    def no_process(*a, **k):
        raise OSError(11, "Resource temporarily unavailable")

    monkeypatch.setattr(_lazworker.subprocess, "Popen", no_process)
    with caplog.at_level("WARNING"):
        a = _collect(open_scan(path, chunk_size=1000, laz_worker=True))
    assert "could not start the LAZ decompression worker" in caplog.text
    b = _collect(open_scan(path, chunk_size=1000, laz_worker=False))
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_threads_become_the_workers_rayon_threads(tmp_path, monkeypatch):
    path = _rich_laz(tmp_path / "a.laz")
    seen = []
    real = _lazworker.subprocess.Popen

    def spy(argv, **kw):
        seen.append(kw["env"].get("RAYON_NUM_THREADS"))
        return real(argv, **kw)

    monkeypatch.setattr(_lazworker.subprocess, "Popen", spy)
    monkeypatch.delenv("RAYON_NUM_THREADS", raising=False)
    a = _collect(open_scan(path, chunk_size=1000, laz_worker=True, threads=1))
    _collect(open_scan(path, chunk_size=1000, laz_worker=True))
    assert seen == ["1", None]
    assert len(a["x"]) == N


def test_worker_selection_skips_unused_layers(tmp_path):
    """Fields the stage does not use (gps_time, classification, ...) are not decompressed,
    and the ones it uses are exact whatever else the file holds."""
    n = 3000
    header = laspy.LasHeader(point_format=7, version="1.4")
    header.scales = [0.001] * 3
    las = laspy.LasData(header)
    xyz = sphere_points(n, seed=6)
    las.x, las.y, las.z = xyz.T
    las.red = las.green = las.blue = np.arange(n, dtype=np.uint16) % 256
    las.gps_time = np.linspace(0, 100, n)
    las.classification = np.arange(n, dtype=np.uint8) % 30
    las.point_source_id = np.arange(n, dtype=np.uint16)
    path = tmp_path / "g.laz"
    las.write(path, laz_backend=laspy.LazBackend.Lazrs)
    src = open_scan(path, chunk_size=1000, laz_worker=True)
    records = list(src.reader._records(src.request(), use_rgb=True))
    assert len(records) == 3
    # a record is valid until the next one is requested: only the last one is still readable
    assert float(np.asarray(records[-1].gps_time).max()) == 0.0  # not decompressed
    d = _collect(src)
    np.testing.assert_array_equal(d["x"], np.asarray(laspy.read(path).x))
    np.testing.assert_array_equal(d["red"], np.arange(n) % 256)


def test_scaled_ground_truth_dimension_is_refused(tmp_path):
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.add_extra_dims(
        [laspy.ExtraBytesParams("gt_label", np.int16, scales=[0.5], offsets=[0.0])]
    )
    las = laspy.LasData(header)
    xyz = sphere_points(10)
    las.x, las.y, las.z = xyz.T
    path = tmp_path / "scaled.laz"
    las.write(path, laz_backend=laspy.LazBackend.Lazrs)
    with pytest.raises(ScanReadError, match=r"scaled\.laz.*gt_label.*unscaled integer"):
        open_scan(path, color="intensity")
