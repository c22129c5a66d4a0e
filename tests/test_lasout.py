"""Tests of cubeseg.io.lasout: the labelled LAS/LAZ keeps every source point and field bit for bit."""

from __future__ import annotations

import datetime
import importlib.util
import uuid
from pathlib import Path

import las_independent
import laspy
import numpy as np
import pytest
from laspy.vlrs.known import ExtraBytesVlr, WktCoordinateSystemVlr
from laspy.vlrs.vlrlist import VLRList

from cubeseg.errors import ConfigError, FormatError, ScanReadError
from cubeseg.io.lasout import (
    NEW_DIMENSIONS,
    SOURCE_CLASSIFICATION,
    STEM_CLASS,
    STEM_CLASS_LEGACY,
    write_labeled_las,
)

HAS_PDAL = importlib.util.find_spec("pdal") is not None

# Random bit patterns in float extra bytes are NaN/inf; laspy's min/max statistics warn on them.
pytestmark = pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")

WKT = (
    'PROJCS["WGS 84 / UTM zone 54N",GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",'
    '6378137,298.257223563]],PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],'
    'PROJECTION["Transverse_Mercator"],UNIT["metre",1],AUTHORITY["EPSG","32654"]]'
)


def _extra_params() -> list[laspy.ExtraBytesParams]:
    return [
        laspy.ExtraBytesParams("tree_id", np.int32, description="tree number"),
        laspy.ExtraBytesParams("gt_label", np.uint8),
        laspy.ExtraBytesParams("normal", "3f4", description="array typed"),
        laspy.ExtraBytesParams(
            "height", np.int16, scales=np.array([0.01]), offsets=np.array([5.0])
        ),
        laspy.ExtraBytesParams("big", np.uint64),
        laspy.ExtraBytesParams("tiny", np.int8),
        laspy.ExtraBytesParams("weight", np.float64),
    ]


def _make_source(
    path: Path, *, point_format: int, n: int = 3001, seed: int = 0, extra_names=()
) -> laspy.LasData:
    """A LAS/LAZ with random bits in every field, edge values, VLRs, a CRS and (1.4) an EVLR."""
    rng = np.random.default_rng(seed)
    version = "1.4" if point_format >= 6 else "1.2"
    hdr = laspy.LasHeader(version=version, point_format=point_format)
    hdr.scales = np.array([0.001, 0.0005, 0.00025])
    hdr.offsets = np.array([-500123.5, 3601234.25, -12.0])
    hdr.add_extra_dims(
        _extra_params() + [laspy.ExtraBytesParams(k, np.float32) for k in extra_names]
    )
    hdr.file_source_id = 4711
    hdr.uuid = uuid.UUID("12345678-1234-5678-1234-567812345678")
    hdr.system_identifier = "cubeseg test scanner"
    hdr.generating_software = "handmade by test_lasout"
    hdr.creation_date = datetime.date(2001, 2, 3)
    hdr.vlrs.append(laspy.VLR("cubeseg_test", 42, "opaque user VLR", bytes(range(256)) * 3))
    if version == "1.4":
        hdr.vlrs.append(WktCoordinateSystemVlr(WKT))
        hdr.global_encoding.wkt = True
    hdr.global_encoding.gps_time_type = laspy.header.GpsTimeType.STANDARD
    arr = np.zeros(n, dtype=hdr.point_format.dtype())
    arr.view(np.uint8)[:] = rng.integers(0, 256, size=arr.nbytes, dtype=np.uint8)
    # Edge values in the first rows: extreme raw coordinates and integers, all flag bits.
    for name in ("X", "Y", "Z"):
        arr[name][0], arr[name][1], arr[name][2] = np.iinfo(np.int32).min, np.iinfo(np.int32).max, 0
    arr["intensity"][:2] = [0, 65535]
    arr["tree_id"][:2] = [np.iinfo(np.int32).min, np.iinfo(np.int32).max]
    arr["big"][:2] = [0, np.iinfo(np.uint64).max]
    arr["gps_time"][:3] = [-1.0e9, 0.0, 1.234567890123e9]
    las = laspy.LasData(hdr)
    las.points = laspy.PackedPointRecord(arr, hdr.point_format)
    if point_format >= 6:
        las.synthetic[3], las.withheld[3], las.key_point[3], las.overlap[3] = 1, 1, 1, 1
        las.classification[4] = 255
    else:
        las.synthetic[3], las.withheld[3], las.key_point[3] = 1, 1, 1
        las.classification[4] = 31
    if version == "1.4":
        las.evlrs = VLRList([laspy.VLR("cubeseg_test", 7, "an EVLR", b"extended payload" * 100)])
    las.write(str(path))
    return las


def _extra(n: int, seed: int = 1) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    prob = rng.random(n).astype(np.float32)
    prob[::7] = np.nan
    return {
        "stem_prob": prob,
        "stem_label": (np.nan_to_num(prob) >= 0.5).astype(np.uint8),
        "n_views": rng.integers(0, 3, n).astype(np.uint8),
    }


def _vlr_key(v) -> tuple:
    data = v.record_data_bytes() if hasattr(v, "record_data_bytes") else v.record_data
    return (type(v).__name__, v.user_id, v.record_id, v.description, bytes(data))


@pytest.mark.parametrize("point_format", [3, 7])
@pytest.mark.parametrize(
    "src_suffix,out_suffix", [(".las", ".laz"), (".laz", ".laz"), (".laz", ".las")]
)
def test_round_trip_keeps_every_bit(tmp_path, point_format, src_suffix, out_suffix):
    src = tmp_path / f"src{src_suffix}"
    _make_source(src, point_format=point_format)
    orig = laspy.read(str(src))
    n = len(orig.points)
    extra = _extra(n)
    out = tmp_path / "labeled" / f"out{out_suffix}"
    write_labeled_las(src, out, extra, chunk_size=777)  # several chunks, a ragged last one
    got = laspy.read(str(out))

    assert len(got.points) == n
    assert got.header.are_points_compressed == (out_suffix == ".laz")
    for name in orig.points.array.dtype.names:  # raw record fields, incl. packed bit fields
        assert got.points.array[name].tobytes() == orig.points.array[name].tobytes(), name
    for name, values in extra.items():
        dtype = NEW_DIMENSIONS[name][0]
        assert got.points.array[name].dtype == dtype
        assert got.points.array[name].tobytes() == values.tobytes(), name
    new_names = list(got.point_format.dimension_names)
    old_names = list(orig.point_format.dimension_names)
    assert new_names == old_names + list(extra)

    h0, h1 = orig.header, got.header
    assert h1.version == h0.version
    assert h1.point_format.id == h0.point_format.id
    np.testing.assert_array_equal(h1.scales, h0.scales)
    np.testing.assert_array_equal(h1.offsets, h0.offsets)
    np.testing.assert_array_equal(h1.mins, h0.mins)
    np.testing.assert_array_equal(h1.maxs, h0.maxs)
    assert h1.global_encoding.value == h0.global_encoding.value
    assert h1.uuid == h0.uuid
    assert h1.file_source_id == h0.file_source_id
    assert h1.system_identifier == h0.system_identifier
    assert h1.generating_software == h0.generating_software
    assert h1.creation_date == h0.creation_date
    np.testing.assert_array_equal(h1.number_of_points_by_return, h0.number_of_points_by_return)
    if point_format == 7:
        assert h1.global_encoding.wkt
        assert any(isinstance(v, WktCoordinateSystemVlr) for v in h1.vlrs)

    other0 = [_vlr_key(v) for v in h0.vlrs if not isinstance(v, ExtraBytesVlr)]
    other1 = [_vlr_key(v) for v in h1.vlrs if not isinstance(v, ExtraBytesVlr)]
    assert other1 == other0
    pos0 = [i for i, v in enumerate(h0.vlrs) if isinstance(v, ExtraBytesVlr)]
    pos1 = [i for i, v in enumerate(h1.vlrs) if isinstance(v, ExtraBytesVlr)]
    assert pos1 == pos0  # the Extra Bytes VLR stays where it was
    eb0 = h0.vlrs.get("ExtraBytesVlr")[0].extra_bytes_structs
    eb1 = h1.vlrs.get("ExtraBytesVlr")[0].extra_bytes_structs
    assert [bytes(s) for s in eb1[: len(eb0)]] == [bytes(s) for s in eb0]
    assert [s.name.decode() for s in eb1[len(eb0) :]] == list(extra)
    ev0 = [_vlr_key(v) for v in (h0.evlrs or [])]
    ev1 = [_vlr_key(v) for v in (h1.evlrs or [])]
    assert ev1 == ev0
    if point_format == 7:
        assert len(ev1) == 1


def test_scaled_and_array_extra_bytes_values_survive(tmp_path):
    src = tmp_path / "src.laz"
    orig = _make_source(src, point_format=7, n=50)
    out = tmp_path / "out.laz"
    write_labeled_las(src, out, _extra(50))
    got = laspy.read(str(out))
    np.testing.assert_array_equal(got["height"], orig["height"])  # scaled values
    assert got.points.array["normal"].shape == (50, 3)
    assert got.points.array["normal"].tobytes() == orig.points.array["normal"].tobytes()


@pytest.mark.parametrize("clash", ["stem_prob", "N_Views"])
def test_existing_dimension_is_not_overwritten(tmp_path, clash):
    src = tmp_path / "src.laz"
    _make_source(src, point_format=7, n=20, extra_names=(clash,))
    out = tmp_path / "out.laz"
    with pytest.raises(
        FormatError, match=rf"already has dimension\(s\) '{clash}'.*does not overwrite"
    ):
        write_labeled_las(src, out, _extra(20))
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [src]


def test_point_count_mismatch(tmp_path):
    src = tmp_path / "src.las"
    _make_source(src, point_format=3, n=20)
    out = tmp_path / "out.laz"
    with pytest.raises(FormatError, match=r"has 20 points but 19 values of 'stem_prob'"):
        write_labeled_las(src, out, _extra(19))
    assert not out.exists()


def test_truncated_source_leaves_no_output(tmp_path):
    src = tmp_path / "src.las"
    _make_source(src, point_format=7, n=5000)
    data = src.read_bytes()
    src.write_bytes(data[: len(data) // 2])
    out = tmp_path / "out.laz"
    with pytest.raises(Exception):  # noqa: B017 - laspy's error for a truncated file
        write_labeled_las(src, out, _extra(5000), chunk_size=500)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == [src]


def test_unknown_engine_lists_valid_ones(tmp_path):
    src = tmp_path / "src.las"
    _make_source(src, point_format=3, n=5)
    with pytest.raises(ConfigError, match="auto, laspy, pdal"):
        write_labeled_las(src, tmp_path / "out.laz", _extra(5), engine="gdal")


@pytest.mark.skipif(HAS_PDAL, reason="pdal is installed")
def test_pdal_engine_without_pdal_is_a_clear_error(tmp_path):
    src = tmp_path / "src.las"
    _make_source(src, point_format=3, n=5)
    with pytest.raises(ConfigError, match=r"needs the `pdal` Python package.*pdal.yaml"):
        write_labeled_las(src, tmp_path / "out.laz", _extra(5), engine="pdal")
    assert not (tmp_path / "out.laz").exists()


@pytest.mark.skipif(not HAS_PDAL, reason="needs the pdal Python package")
def test_pdal_engine_matches_laspy(tmp_path):
    src = tmp_path / "src.laz"
    _make_source(src, point_format=7, n=500)
    extra = _extra(500)
    write_labeled_las(src, tmp_path / "a.laz", extra, engine="laspy")
    write_labeled_las(src, tmp_path / "b.laz", extra, engine="pdal")
    a, b = laspy.read(str(tmp_path / "a.laz")), laspy.read(str(tmp_path / "b.laz"))
    for name in a.point_format.dimension_names:
        np.testing.assert_array_equal(np.asarray(a[name]), np.asarray(b[name]), err_msg=name)
    np.testing.assert_array_equal(a.header.scales, b.header.scales)
    np.testing.assert_array_equal(a.header.offsets, b.header.offsets)


def test_unknown_scan_type(tmp_path):
    src = tmp_path / "scan.xyz"
    src.write_text("0 0 0\n")
    with pytest.raises(
        ScanReadError, match=r"unknown scan type '.xyz'.*\.las, \.laz, \.e57, \.ptx"
    ):
        write_labeled_las(src, tmp_path / "out.laz", _extra(1))


def test_wrong_dtype_is_refused(tmp_path):
    src = tmp_path / "src.las"
    _make_source(src, point_format=3, n=5)
    extra = _extra(5)
    extra["stem_prob"] = extra["stem_prob"].astype(np.float64)
    with pytest.raises(ValueError, match="'stem_prob' is float64; expected float32"):
        write_labeled_las(src, tmp_path / "out.laz", extra)


# --------------------------------------------------------------------------- E57 / PTX sources


def _write_e57(path: Path, n: int = 12) -> None:
    import pye57

    rng = np.random.default_rng(3)
    data = {
        "cartesianX": rng.uniform(-30, 30, n) + 1000.0,
        "cartesianY": rng.uniform(-30, 30, n) - 2000.0,
        "cartesianZ": rng.uniform(-2, 20, n),
        "intensity": rng.uniform(0, 2047, n).astype(np.float32),
        "colorRed": rng.integers(0, 256, n).astype(np.uint8),
        "colorGreen": rng.integers(0, 256, n).astype(np.uint8),
        "colorBlue": rng.integers(0, 256, n).astype(np.uint8),
        "rowIndex": np.arange(n) % 4,
        "columnIndex": np.arange(n) // 4,
        "cartesianInvalidState": (np.arange(n) % 5 == 2).astype(np.int8),
    }
    e57 = pye57.E57(str(path), mode="w")
    e57.write_scan_raw(data, name="scan0")
    e57.close()


def _write_ptx(path: Path) -> None:
    """2 columns x 3 rows, no colour, a translation in the transform, one point without return."""
    lines = ["2", "3", "100 200 5", "1 0 0", "0 1 0", "0 0 1"]
    lines += ["1 0 0 0", "0 1 0 0", "0 0 1 0", "100 200 5 1"]
    pts = [(1.5, 2.25, -0.5, 0.1), (0, 0, 0, 0.5), (-3.0, 4.0, 1.0, 1.0)]
    pts += [(2.0, -1.0, 0.25, 0.0), (0.5, 0.5, 0.5, 0.75), (-1.0, -1.0, 2.0, 0.3)]
    lines += [" ".join(f"{v:.6f}" for v in p) for p in pts]
    path.write_text("\n".join(lines) + "\n")


def _reader_points(path: Path, color: str) -> dict[str, np.ndarray]:
    from cubeseg.io.source import open_scan

    chunks = list(open_scan(path, color=color).chunks())
    return {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}


def _grid_source(tmp_path: Path, kind: str) -> Path:
    """A small E57 (skipped without pye57) or PTX scan."""
    src = tmp_path / f"scan.{kind}"
    if kind == "e57":
        pytest.importorskip("pye57")
        _write_e57(src)
    else:
        _write_ptx(src)
    return src


@pytest.mark.parametrize("kind", ["e57", "ptx"])
def test_grid_sources_become_point_format_7(tmp_path, kind):
    src = _grid_source(tmp_path, kind)
    if kind == "e57":
        ref = _reader_points(src, "rgb")
    else:
        ref = _reader_points(src, "intensity")
    n = len(ref["x"])
    extra = _extra(n)
    out = tmp_path / "out.laz"
    write_labeled_las(src, out, extra, chunk_size=5)
    got = laspy.read(str(out))
    assert got.header.version == laspy.header.Version(1, 4)
    assert got.header.point_format.id == 7
    np.testing.assert_array_equal(got.header.scales, [0.0001] * 3)
    assert len(got.points) == n
    valid = ref["valid"]
    for c in ("x", "y", "z"):  # file coordinates, 0.1 mm quantisation
        np.testing.assert_allclose(np.asarray(got[c])[valid], ref[c][valid], rtol=0, atol=5.1e-5)
    np.testing.assert_array_equal(got["valid"], valid.astype(np.uint8))
    np.testing.assert_array_equal(got["row_index"], ref["row_index"])
    np.testing.assert_array_equal(got["column_index"], ref["column_index"])
    assert got["source_intensity"].tobytes() == ref["intensity"].astype(np.float32).tobytes()
    if kind == "e57":  # colour 8 -> 16 bit; intensity outside [0, 1]: min..max -> 0..65535
        for c in ("red", "green", "blue"):
            np.testing.assert_array_equal(got[c], ref[c].astype(np.uint16) * 257)
        inten = ref["intensity"].astype(np.float64)
        lo, hi = inten.min(), inten.max()
        expect = np.rint((inten - lo) / (hi - lo) * 65535)
        np.testing.assert_array_equal(got["intensity"], expect.astype(np.uint16))
    else:  # PTX without colour: RGB 0; normalised intensity * 65535; transform applied
        for c in ("red", "green", "blue"):
            assert not np.asarray(got[c]).any()
        expect = np.rint(ref["intensity"].astype(np.float64) * 65535)
        np.testing.assert_array_equal(got["intensity"], expect.astype(np.uint16))
        np.testing.assert_allclose(np.asarray(got.x)[0], 101.5, atol=1e-4)
        assert got["valid"][1] == 0
    for name, values in extra.items():
        assert got.points.array[name].tobytes() == values.tobytes()


def test_grid_source_point_count_mismatch(tmp_path):
    src = tmp_path / "scan.ptx"
    _write_ptx(src)
    out = tmp_path / "out.laz"
    with pytest.raises(FormatError, match=r"has 6 points but 5 values of 'stem_prob'"):
        write_labeled_las(src, out, _extra(5))
    assert not out.exists()


def test_intensity_to_u16_rules():
    from cubeseg.io.lasout import intensity_to_u16

    v = np.array([0.0, 0.5, 1.0, np.nan], dtype=np.float32)
    np.testing.assert_array_equal(intensity_to_u16(v, (0.0, 1.0)), [0, 32768, 65535, 0])
    w = np.array([-2048.0, 0.0, 2047.0])
    np.testing.assert_array_equal(intensity_to_u16(w, (-2048.0, 2047.0)), [0, 32776, 65535])


# --------------------------------------------------------------------------- LAS classes


def _classes_case(tmp_path: Path, point_format: int, suffix: str, n: int = 2003):
    src = tmp_path / f"src{suffix}"
    _make_source(src, point_format=point_format, n=n)  # random class bytes and flags
    extra = _extra(n)
    ground = np.random.default_rng(9).random(n) < 0.3
    return src, extra, ground


@pytest.mark.parametrize(
    "point_format,src_suffix,out_suffix",
    [(3, ".las", ".laz"), (7, ".laz", ".laz"), (7, ".las", ".las")],
)
def test_las_classes_as_an_independent_reader_sees_them(
    tmp_path, point_format, src_suffix, out_suffix
):
    """lazrs and a header/VLR parser of our own (tests/las_independent.py), not laspy."""
    src, extra, ground = _classes_case(tmp_path, point_format, src_suffix)
    out = tmp_path / f"out{out_suffix}"
    write_labeled_las(src, out, extra, chunk_size=777, las_classes={"enabled": True}, ground=ground)
    ref, got = las_independent.read(src), las_independent.read(out)

    stem = extra["stem_label"] == 1
    stem_class = STEM_CLASS if point_format >= 6 else STEM_CLASS_LEGACY
    want = np.where(stem, stem_class, np.where(ground, 2, 1))
    np.testing.assert_array_equal(got.classification(), want)
    counts = {
        int(k): int(v)
        for k, v in np.column_stack(np.unique(got.classification(), return_counts=True))
    }
    assert counts == {1: int((~stem & ~ground).sum()), 2: int((~stem & ground).sum()),
                      stem_class: int(stem.sum())}  # fmt: skip
    # the source's class, bit for bit, and its flags where they were
    kept = got.points[SOURCE_CLASSIFICATION]
    assert kept.dtype == np.uint8
    np.testing.assert_array_equal(kept, ref.classification())
    np.testing.assert_array_equal(got.class_flags(), ref.class_flags())
    assert ref.class_flags().any() and (ref.classification() > 2).any()  # the test can fail
    if point_format >= 6:
        assert ref.classification().max() == 255  # all 8 bits of formats 6-10
    for name in ref.points.dtype.names:  # every other field (bit fields as bytes) unchanged
        if name not in ("class_byte", "classification"):
            assert got.points[name].tobytes() == ref.points[name].tobytes(), name
    # the descriptors: no_data NaN on the float one, none on the integers; exact min/max
    dims = {d.name: d for d in got.extra[len(ref.extra) :]}
    assert list(dims) == [*extra, SOURCE_CLASSIFICATION]
    assert dims["stem_prob"].data_type == 9 and dims["stem_prob"].options & 1
    assert np.isnan(dims["stem_prob"].no_data)
    assert dims["stem_label"].no_data is None and dims["n_views"].no_data is None
    sc = dims[SOURCE_CLASSIFICATION]
    assert (sc.data_type, sc.no_data) == (1, None)
    assert (sc.minimum, sc.maximum) == (int(kept.min()), int(kept.max()))
    assert sc.description == "classification before cubeseg"
    # laspy reads the same
    back = laspy.read(str(out))
    np.testing.assert_array_equal(np.asarray(back.classification), want)
    np.testing.assert_array_equal(back[SOURCE_CLASSIFICATION], kept)


def test_las_classes_off_leaves_classification(tmp_path):
    src, extra, ground = _classes_case(tmp_path, 7, ".laz", n=300)
    out = tmp_path / "out.laz"
    write_labeled_las(src, out, extra, las_classes={"enabled": False}, ground=ground)
    ref, got = las_independent.read(src), las_independent.read(out)
    np.testing.assert_array_equal(got.classification(), ref.classification())
    assert SOURCE_CLASSIFICATION not in got.points.dtype.names
    assert np.isnan({d.name: d for d in got.extra}["stem_prob"].no_data)  # no_data either way


def test_las_classes_custom_codes_and_no_ground(tmp_path):
    src, extra, _ = _classes_case(tmp_path, 1, ".las", n=200)
    out = tmp_path / "out.las"
    write_labeled_las(src, out, extra, las_classes={"stem_legacy": 20})
    got = las_independent.read(out)
    stem = extra["stem_label"] == 1
    np.testing.assert_array_equal(got.classification(), np.where(stem, 20, 1))


@pytest.mark.parametrize(
    "settings,message",
    [
        ({"stem": 2}, r"las_classes.stem is 2, the class cubeseg gives ground"),
        ({"stem_legacy": 1}, r"stem_legacy is 1, the class cubeseg gives points neither"),
        ({"stem_legacy": 64}, r"stem_legacy is 64; expected an integer class code 0-31"),
        ({"stem": 300}, r"stem is 300; expected an integer class code 0-255"),
        ({"stem_class": 64}, r"unknown key\(s\) stem_class; expected enabled, stem, stem_legacy"),
    ],
)
def test_bad_las_classes_name_the_key(tmp_path, settings, message):
    src, extra, _ = _classes_case(tmp_path, 7, ".laz", n=20)
    with pytest.raises(ConfigError, match=message):
        write_labeled_las(src, tmp_path / "out.laz", extra, las_classes=settings)
    assert not (tmp_path / "out.laz").exists()


def test_las_classes_refuse_a_source_with_that_dimension(tmp_path):
    src = tmp_path / "src.laz"
    _make_source(src, point_format=7, n=30, extra_names=("Source_Classification",))
    with pytest.raises(FormatError, match="already has dimension.*Source_Classification"):
        write_labeled_las(src, tmp_path / "out.laz", _extra(30), las_classes={})


@pytest.mark.parametrize("kind", ["e57", "ptx"])
def test_grid_source_las_classes(tmp_path, kind):
    src = _grid_source(tmp_path, kind)
    n = 12 if kind == "e57" else 6
    extra = _extra(n)
    ground = np.arange(n) % 3 == 0
    out = tmp_path / "out.laz"
    write_labeled_las(src, out, extra, las_classes={"enabled": True}, ground=ground)
    got = las_independent.read(out)
    stem = extra["stem_label"] == 1
    np.testing.assert_array_equal(got.classification(), np.where(stem, 64, np.where(ground, 2, 1)))
    assert SOURCE_CLASSIFICATION not in got.points.dtype.names  # nothing to keep
    floats = {d.name: d for d in got.extra if d.data_type == 9}
    assert set(floats) == {"stem_prob", "source_intensity"}
    assert all(np.isnan(d.no_data) for d in floats.values())
