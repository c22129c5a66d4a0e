"""Tests of cubeseg.io.lazsplice: the spliced labelled LAZ is the file laspy writes, byte for byte."""

from __future__ import annotations

import io
import logging
import struct
from pathlib import Path

import las_independent
import laspy
import lazrs
import numpy as np
import pytest
from test_lasout import _extra, _make_source

from cubeseg.errors import ScanReadError
from cubeseg.io import lazsplice
from cubeseg.io.lasout import SOURCE_CLASSIFICATION, write_labeled_las

pytestmark = pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")

N = 120_001  # three chunks of lazrs' 50,000 points, the last one ragged


@pytest.fixture
def spliced(monkeypatch):
    """The calls that went through lazsplice.write (the real function, counted)."""
    calls: list[Path] = []
    real = lazsplice.write

    def counted(fh, src, *args, **kwargs):
        calls.append(Path(src))
        return real(fh, src, *args, **kwargs)

    monkeypatch.setattr(lazsplice, "write", counted)
    return calls


def _both(tmp_path: Path, src: Path, extra, **kwargs) -> tuple[Path, Path]:
    a, b = tmp_path / "spliced.laz", tmp_path / "laspy.laz"
    write_labeled_las(src, a, extra, **kwargs)
    write_labeled_las(src, b, extra, splice=False, **kwargs)
    return a, b


@pytest.mark.parametrize("point_format", [6, 7, 8])
@pytest.mark.parametrize("classes", [True, False])
def test_spliced_file_is_laspys_byte_for_byte(tmp_path, spliced, point_format, classes):
    """Random bits in every field: the scanner channel, the returns and the classes change
    from point to point, the chunks' contexts switch all the time; an EVLR, a CRS."""
    src = tmp_path / "src.laz"
    _make_source(src, point_format=point_format, n=N, seed=point_format)
    extra = _extra(N, seed=3)
    extra["stem_instance"] = np.random.default_rng(4).integers(0, 9, N).astype(np.uint32)
    ground = np.random.default_rng(5).random(N) < 0.3
    a, b = _both(tmp_path, src, extra, las_classes={"enabled": classes}, ground=ground)
    assert spliced == [src]  # the first write spliced, the second did not
    assert a.read_bytes() == b.read_bytes()
    got, ref = las_independent.read(a), las_independent.read(src)  # lazrs, not laspy
    for name in ref.points.dtype.names:
        if name not in ("class_byte", "classification"):
            assert got.points[name].tobytes() == ref.points[name].tobytes(), name
    if classes:
        np.testing.assert_array_equal(got.points[SOURCE_CLASSIFICATION], ref.classification())
        assert (got.classification() != ref.classification()).any()  # the test can fail
    else:
        np.testing.assert_array_equal(got.classification(), ref.classification())
    for name, values in extra.items():
        assert got.points[name].tobytes() == values.tobytes(), name


def test_a_source_without_extra_bytes_and_steady_fields(tmp_path, spliced):
    """Fields that never change leave empty layers; the copy gets a BYTE14 item of its own."""
    hdr = laspy.LasHeader(version="1.4", point_format=6)
    las = laspy.LasData(hdr)
    rng = np.random.default_rng(0)
    las.x = np.cumsum(rng.normal(0, 0.01, N))
    las.y = np.cumsum(rng.normal(0, 0.01, N))
    las.z = rng.normal(0, 1, N)
    las.return_number[:] = 1
    las.number_of_returns[:] = 1
    las.classification[:] = 7
    src = tmp_path / "src.laz"
    las.write(str(src))
    extra = _extra(N)
    a, b = _both(tmp_path, src, extra, las_classes={"enabled": True}, ground=None)
    assert spliced == [src]
    assert a.read_bytes() == b.read_bytes()


def _laszip_vlr(path: Path) -> bytes:
    with laspy.open(str(path)) as reader:
        return bytes(next(v for v in reader.header.vlrs if v.record_id == 22204).record_data)


def _rechunk(src: Path, out: Path, chunk_size: int) -> None:
    """``src`` (LAZ 1.4, no EVLR) compressed again in chunks of ``chunk_size`` points."""
    las = laspy.read(str(src))
    data = src.read_bytes()
    hdr = laspy.open(str(src)).header
    old = _laszip_vlr(src)
    new = old[:12] + struct.pack("<I", chunk_size) + old[16:]
    buf = io.BytesIO()
    compressor = lazrs.ParLasZipCompressor(buf, lazrs.LazVlr(new))
    compressor.compress_many(np.frombuffer(las.points.array, np.uint8))
    compressor.done()
    head = bytearray(data[: hdr.offset_to_point_data])
    at = bytes(head).index(old)
    head[at : at + len(old)] = new
    points = bytearray(buf.getvalue())  # its offset to the chunk table counts from 0
    struct.pack_into("<q", points, 0, struct.unpack_from("<q", points, 0)[0] + len(head))
    out.write_bytes(bytes(head) + bytes(points))


def test_a_source_in_chunks_of_another_size_keeps_them(tmp_path, spliced):
    base = tmp_path / "base.laz"
    hdr = laspy.LasHeader(version="1.4", point_format=7)
    las = laspy.LasData(hdr)
    rng = np.random.default_rng(1)
    las.x, las.y, las.z = rng.normal(0, 10, (3, N))
    las.red = rng.integers(0, 65535, N).astype(np.uint16)
    las.gps_time = np.arange(N) * 1e-5
    las.return_number[:] = rng.integers(1, 3, N)
    las.number_of_returns[:] = 2
    las.write(str(base))
    src = tmp_path / "src.laz"
    _rechunk(base, src, 7_000)
    assert lazrs.LazVlr(_laszip_vlr(src)).chunk_size() == 7_000
    extra = _extra(N)
    a, b = _both(tmp_path, src, extra, las_classes={"enabled": True}, ground=None)
    assert spliced == [src]
    assert lazrs.LazVlr(_laszip_vlr(a)).chunk_size() == 7_000
    # not laspy's file (chunks of 50,000) but its points, header fields and VLRs
    ga, gb = laspy.read(str(a)), laspy.read(str(b))
    assert ga.points.array.tobytes() == gb.points.array.tobytes()
    np.testing.assert_array_equal(ga.header.mins, gb.header.mins)
    np.testing.assert_array_equal(ga.header.maxs, gb.header.maxs)
    np.testing.assert_array_equal(
        ga.header.number_of_points_by_return, gb.header.number_of_points_by_return
    )
    assert [bytes(s) for s in ga.header.vlrs.get("ExtraBytesVlr")[0].extra_bytes_structs] == [
        bytes(s) for s in gb.header.vlrs.get("ExtraBytesVlr")[0].extra_bytes_structs
    ]


@pytest.mark.parametrize("point_format,suffix", [(3, ".laz"), (7, ".las")])
def test_other_sources_are_compressed_again(tmp_path, spliced, point_format, suffix):
    src = tmp_path / f"src{suffix}"
    _make_source(src, point_format=point_format, n=2000)
    a, b = _both(tmp_path, src, _extra(2000), las_classes={"enabled": True}, ground=None)
    assert spliced == []
    assert a.read_bytes() == b.read_bytes()


def test_a_chunk_unlike_its_table_falls_back_to_laspy(tmp_path, spliced, caplog):
    """A chunk whose point count disagrees with the table: nothing spliced is kept, laspy
    writes the file and a warning names the chunk."""
    src = tmp_path / "src.laz"
    _make_source(src, point_format=7, n=N)
    hdr = laspy.open(str(src)).header
    data = bytearray(src.read_bytes())
    first_chunk = hdr.offset_to_point_data + 8
    count_at = first_chunk + hdr.point_format.size
    assert struct.unpack_from("<I", data, count_at)[0] == 50_000
    struct.pack_into("<I", data, count_at, 49_999)  # lazrs itself does not read it
    src.write_bytes(bytes(data))
    extra = _extra(N)
    with caplog.at_level(logging.WARNING, logger="cubeseg.io.lasout"):
        a, b = _both(tmp_path, src, extra, las_classes={"enabled": True}, ground=None)
    assert spliced == [src]
    assert "chunk 0: holds 49999 points, the chunk table says 50000" in caplog.text
    assert a.read_bytes() == b.read_bytes()


def test_plan_refuses_what_it_cannot_splice(tmp_path):
    src = tmp_path / "src.laz"
    _make_source(src, point_format=3, n=10)
    hdr = laspy.open(str(src)).header
    assert lazsplice.plan(hdr, hdr) is None  # point format 3: not layered
    src7 = tmp_path / "src7.laz"
    _make_source(src7, point_format=7, n=10)
    hdr7 = laspy.open(str(src7)).header
    assert lazsplice.plan(hdr7, hdr7) is None  # no new bytes to add


@pytest.mark.parametrize("splice", [True, False])
def test_a_truncated_laz_is_a_clear_error_and_leaves_no_output(tmp_path, splice):
    src = tmp_path / "src.laz"
    _make_source(src, point_format=7, n=N)
    data = src.read_bytes()
    src.write_bytes(data[: len(data) // 2])
    out = tmp_path / "out" / "labeled.laz"
    with pytest.raises(ScanReadError, match=r"src\.laz: cannot decompress the LAZ scan's points"):
        write_labeled_las(src, out, _extra(N), las_classes={"enabled": True}, splice=splice)
    assert not out.parent.exists() or list(out.parent.iterdir()) == []
