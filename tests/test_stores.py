"""cubeseg.io.stores: every intermediate file has one opener, and every opener one wording.

The wording of a bad file is ``{path}: {problem}; expected {what} written by the '{rule}'
rule. Delete it and rerun that rule.``; these tests check it for each file kind and each
kind of defect, on real files written by the stores' own writers.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import zarr
from spherical_fixtures import sphere_points, write_las

from cubeseg.errors import FormatError
from cubeseg.io import stores
from cubeseg.io.source import ColorDepthChanged, open_scan


def wording(path: Path, problem: str, kind: str) -> str:
    """The regex of the one wording, for ``problem`` (a regex) of a ``kind`` file."""
    what, rule = stores.KINDS[kind]
    return (
        rf"(?s)^{re.escape(str(path))}: {problem}; expected {re.escape(what)} written by the "
        rf"'{rule}' rule\. Delete it and rerun that rule\.$"
    )


def _spherical(path: Path, n: int = 10, **override: pa.Array) -> Path:
    cols = {
        name: pa.array(np.zeros(n, dtype=t.to_pandas_dtype()), type=t)
        for name, t in stores.COLUMN_TYPES.items()
        if name not in stores.OPTIONAL_COLUMNS
    }
    cols.update(override)
    pq.write_table(pa.table(cols), path)
    return path


def _faces(path: Path, n_views=1, n_faces=2, size=4, n_points=10, **attrs) -> stores.FacesStore:
    writer = stores.create_faces(path, n_views, n_points, n_points)
    writer.create_images(
        n_views, n_faces, size, gt=True, intensity=bool(attrs.get("has_intensity"))
    )
    writer.finish(
        {"faces": ["px", "py"][:n_faces], "yaw_offsets_deg": [0.0] * n_views,
         "face_size": size, "scan": "s", "source_sha256": "ab" * 32, **attrs}
    )  # fmt: skip
    return stores.open_faces(path, ())


# ----------------------------------------------------------------- spherical Parquet


def test_spherical_opens_and_reads(tmp_path):
    path = _spherical(tmp_path / "s.parquet")
    sph = stores.open_spherical(path, columns=("x", "range", "valid"))
    assert sph.n_points == 10 and sph.metadata == {}
    cols = sph.read(("x", "valid"))
    assert cols["x"].dtype == np.float64 and cols["valid"].dtype == bool


def test_spherical_reads_in_batches_into_one_xyz_array(tmp_path):
    # several row groups, read a few rows at a time: the same values as whole columns
    path = tmp_path / "s.parquet"
    rng = np.random.default_rng(0)
    table = pa.table(
        {c: pa.array(rng.normal(size=10).astype(np.float32)) for c in ("x", "y", "z", "range")}
        | {"valid": pa.array(rng.random(10) > 0.3)}
    )
    pq.write_table(table, path, row_group_size=3)
    sph = stores.open_spherical(path, columns=("x", "y", "z", "range", "valid"))
    got = sph.read(("range", "x", "y", "z", "valid"), xyz=True, chunk_size=2)
    assert sorted(got) == ["range", "valid", "xyz"]
    assert got["xyz"].dtype == np.float64 and got["xyz"].flags.c_contiguous
    for j, c in enumerate("xyz"):
        np.testing.assert_array_equal(got["xyz"][:, j], table.column(c).to_numpy())
    np.testing.assert_array_equal(got["valid"], table.column("valid").to_numpy())
    np.testing.assert_array_equal(got["range"], table.column("range").to_numpy())
    with pytest.raises(ValueError, match="needs x, y and z"):
        sph.read(("x", "valid"), xyz=True)


@pytest.mark.parametrize(
    "make,problem",
    [
        (lambda p: p.write_text("not parquet"), r"cannot be read as Parquet \(.*\)"),
        (
            lambda p: pq.write_table(pa.table({"x": pa.array([1.0])}), p),
            r"column\(s\) y, z, range, valid missing \(found x\)",
        ),
        (
            lambda p: _spherical(p, red=pa.array(np.zeros(10, np.int16))),
            r"column 'red' has type int16; expected uint8",
        ),
    ],
)
def test_spherical_defects_have_the_one_wording(tmp_path, make, problem):
    path = tmp_path / "bad.parquet"
    make(path)
    with pytest.raises(FormatError, match=wording(path, problem, "spherical")):
        stores.open_spherical(path)


def test_spherical_accepts_the_other_float_width(tmp_path):
    path = _spherical(tmp_path / "f.parquet", x=pa.array(np.zeros(10, np.float32)))
    assert stores.open_spherical(path).read(["x"])["x"].dtype == np.float32


# ----------------------------------------------------------------- faces and predictions


def test_faces_defects_have_the_one_wording(tmp_path):
    missing = tmp_path / "none.zarr"
    with pytest.raises(
        FormatError, match=wording(missing, r"cannot be opened as a Zarr group \(.*\)", "faces")
    ):
        stores.open_faces(missing)
    path = tmp_path / "f.zarr"
    _faces(path)
    with pytest.raises(
        FormatError, match=wording(path, r"array\(s\) 'x' missing \(found .*\)", "faces")
    ):
        stores.open_faces(path, ("rgb", "x"))
    g = zarr.open_group(str(path), mode="a")
    g.attrs["faces"] = ["px"]
    with pytest.raises(
        FormatError,
        match=wording(path, "attribute 'faces' lists 1 faces but the arrays hold 2", "faces"),
    ):
        stores.open_faces(path)
    g.attrs["faces"] = ["px", "py"]
    g.create_array("gt_mask", shape=(1, 2, 8, 8), dtype="uint8", overwrite=True)
    with pytest.raises(
        FormatError, match=wording(path, r"the image arrays disagree in shape \(.*\)", "faces")
    ):
        stores.open_faces(path)


def test_faces_intensity_is_checked_like_the_other_images(tmp_path):
    path = tmp_path / "i.zarr"
    faces = _faces(path, n_views=2, has_intensity=True)
    inten = faces["intensity"]
    assert inten.shape == (2, 2, 4, 4) and inten.dtype == np.float32
    assert inten.chunks == faces["depth"].chunks == (1, 1, 4, 4) and np.isnan(inten[...]).all()
    assert stores.open_faces(path, ("intensity", "point_index"))["intensity"].shape == (2, 2, 4, 4)
    g = zarr.open_group(str(path), mode="a")
    g.create_array("intensity", shape=(2, 2, 8, 8), dtype="float32", overwrite=True)
    problem = r"the image arrays disagree in shape \(.*intensity \(2, 2, 8, 8\)\)"
    with pytest.raises(FormatError, match=wording(path, problem, "faces")):
        stores.open_faces(path, ("intensity",))


@pytest.mark.parametrize(
    "attrs,problem",
    [
        (
            {"has_intensity": False},
            r"array 'intensity' missing: its scan has no intensity \(the spherical Parquet had no "
            r"'intensity' column, so the cubemap rule wrote none\); a model that needs intensity "
            r"cannot segment this scan",
        ),
        ({}, r"array 'intensity' missing \(a store of an older cubeseg, .*\)"),
    ],
)
def test_faces_without_intensity_say_why_when_asked(tmp_path, attrs, problem):
    path = tmp_path / "n.zarr"
    faces = _faces(path, **attrs)
    assert "intensity" not in faces
    with pytest.raises(FormatError, match=wording(path, problem, "faces")):
        stores.open_faces(path, ("rgb", "intensity"))


def test_predictions_belong_to_their_faces(tmp_path):
    faces_path = tmp_path / "f.zarr"
    faces = _faces(faces_path)
    pred_path = tmp_path / "p.zarr"
    prob = stores.create_predictions(pred_path, faces, faces_path, model="m")
    assert prob.shape == (1, 2, 4, 4) and np.isnan(prob[...]).all()
    group = stores.open_predictions(pred_path, faces, faces_path)
    assert group.attrs["model"] == "m" and group.attrs["scan"] == "s"
    zarr.open_group(str(pred_path), mode="a").attrs["face_size"] = 8
    problem = (
        rf"it does not belong to the faces store {re.escape(str(faces_path))}: face_size differ .*"
    )
    with pytest.raises(FormatError, match=wording(pred_path, problem, "predictions")):
        stores.open_predictions(pred_path, faces, faces_path)
    # shapes only (the report's and the evaluation's check): the attributes do not matter
    stores.open_predictions(pred_path, faces, faces_path, attributes=False)
    empty = tmp_path / "e.zarr"
    zarr.open_group(str(empty), mode="w", zarr_format=3)
    with pytest.raises(
        FormatError,
        match=wording(empty, r"array\(s\) 'prob' missing \(found none\)", "predictions"),
    ):
        stores.open_predictions(empty)


@pytest.mark.parametrize("engine", ["open_zarr", "open_dataset"])
def test_stores_open_in_xarray_and_select_a_face_by_name(tmp_path, engine):
    """Consolidated metadata, dimension names and coordinates: xarray needs nothing else."""
    xr = pytest.importorskip("xarray")
    faces_path, pred_path = tmp_path / "f.zarr", tmp_path / "p.zarr"
    faces = _faces(faces_path, n_views=2, n_faces=2, size=4, n_points=10)
    g = zarr.open_group(str(faces_path), mode="r+", use_consolidated=False)
    g["rgb"][1, 0, 2, 3] = [10, 20, 30]  # values only: the consolidated metadata stays true
    g["point_face"][1, :3] = [0, 1, 1]
    prob = stores.create_predictions(pred_path, faces, faces_path, model="m")
    prob[1, 1, 0, 0] = 0.25
    opened = []
    for path in (faces_path, pred_path):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no warning: consolidated, known dtypes
            if engine == "open_zarr":
                ds = xr.open_zarr(path)
            else:
                ds = xr.open_dataset(path, engine="zarr")
        opened.append(ds)
    fx, px = opened
    assert list(fx["face"].values) == ["px", "py"] and list(px["face"].values) == ["px", "py"]
    assert fx["rgb"].dims == ("view", "face", "row", "col", "channel")
    assert fx["point_face"].dims == ("view", "point")
    assert px["prob"].dims == ("view", "face", "row", "col")
    assert list(fx["channel"].values) == ["red", "green", "blue"] and "channel" not in px.dims
    np.testing.assert_array_equal(fx["view"].values, [0.0, 0.0])
    one = fx.sel(face="px").isel(view=1)
    assert one["rgb"].sel(channel="green").values[2, 3] == 20
    np.testing.assert_array_equal(fx["point_face"].values[1, :4], [0, 1, 1, -1])
    assert float(px["prob"].sel(face="py").values[1, 0, 0]) == 0.25
    assert np.isnan(px["prob"].sel(face="px").values).all()
    assert fx.attrs["format"] == stores.FACES_FORMAT and px.attrs["model"] == "m"


def test_faces_store_of_an_older_cubeseg_is_named(tmp_path):
    path = tmp_path / "old.zarr"
    g = zarr.open_group(str(path), mode="w", zarr_format=3)
    g.create_array("face", data=np.zeros((1, 5), np.int8))
    g.create_array("pixel", data=np.zeros((1, 5), np.int32))
    g.create_array("depth", data=np.zeros((1, 2, 4, 4), np.float32))
    problem = (
        r"array\(s\) 'point_face', 'point_pixel' missing \(found depth, face, pixel\) \(a store "
        r"of an older cubeseg, whose per-point arrays were 'face' and 'pixel'\)"
    )
    with pytest.raises(FormatError, match=wording(path, problem, "faces")):
        stores.open_faces(path, ("face", "pixel", "depth"))


def test_faces_store_keys_keep_the_readers_names(tmp_path):
    faces = _faces(tmp_path / "f.zarr", n_points=10)
    assert set(faces) == {"rgb", "depth", "point_index", "count", "gt_mask", "face", "pixel"}
    assert faces["face"].shape == (1, 10) and faces["face"].dtype == np.int8  # point_face
    assert faces["pixel"].dtype == np.int32
    assert "channel" not in faces and "view" not in faces
    with pytest.raises(KeyError):
        faces["point_face"]


def test_faces_must_match_their_spherical_parquet(tmp_path):
    faces_path = tmp_path / "f.zarr"
    faces = _faces(faces_path, n_points=10)
    sph = stores.open_spherical(_spherical(tmp_path / "s.parquet", n=7))
    problem = r"its per-point arrays have shape \(1, 10\) but the spherical Parquet .* has 7 points"
    with pytest.raises(FormatError, match=wording(faces_path, problem, "faces")):
        stores.check_faces_match_spherical(faces, faces_path, sph)


# ----------------------------------------------------------------- ground Parquet


def test_ground_round_trip_and_defects(tmp_path):
    path = tmp_path / "g.parquet"
    ground = np.array([True, False, True])
    height = np.array([0.0, 1.5, np.nan], dtype=np.float32)
    stores.write_ground_file(path, ground, height, method="csf", params={"cell_m": 0.5})
    got_ground, got_height = stores.read_ground(path, 3)
    np.testing.assert_array_equal(got_ground, ground)
    np.testing.assert_array_equal(got_height, height)
    meta = pq.read_schema(path).metadata
    assert meta[b"cubeseg.format"] == stores.GROUND_FORMAT.encode()
    assert meta[b"cubeseg.n_ground"] == b"2"
    problem = r"it has 3 rows but the scan 4 points \(out of step\)"
    with pytest.raises(FormatError, match=wording(path, problem, "ground")):
        stores.read_ground(path, 4)
    bad = tmp_path / "bad.parquet"
    pq.write_table(pa.table({"x": [1.0]}), bad)
    with pytest.raises(
        FormatError,
        match=wording(bad, r"cannot read the columns ground, height_m \(.*\)", "ground"),
    ):
        stores.read_ground(bad, 1)
    nulls = tmp_path / "nulls.parquet"
    pq.write_table(
        pa.table(
            {"ground": pa.array([True, None]), "height_m": pa.array([0.0, 1.0], pa.float32())}
        ),
        nulls,
    )
    problem = r"column 'ground' has 1 nulls; cubeseg's files hold none .*"
    with pytest.raises(FormatError, match=wording(nulls, problem, "ground")):
        stores.read_ground(nulls, 2)


def test_reading_the_stores_does_not_import_pandas(tmp_path):
    # pandas' import costs about a second per job; Array.to_numpy would pay it
    import subprocess
    import sys

    path = tmp_path / "g.parquet"
    stores.write_ground_file(path, np.ones(3, bool), np.zeros(3, np.float32), method="csf",
                             params={})  # fmt: skip
    code = (
        "import sys\nfrom cubeseg.io import stores\n"
        f"stores.read_ground({str(path)!r}, 3)\n"
        "assert 'pandas' not in sys.modules, 'pandas was imported'\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr


# ----------------------------------------------------------------- the reader protocol


def test_guessing_the_colour_depth_is_public_and_restartable(tmp_path):
    """8-bit-looking first chunks, 16-bit later: a guessing read raises ColorDepthChanged,
    and the next read gives every chunk with the 16-bit rule, as a pre-pass would."""
    n = 400
    rgb = np.full((n, 3), 200, dtype=np.int64)
    rgb[350:] = 60_000
    path = write_las(tmp_path / "late16.las", sphere_points(n, seed=3), rgb=rgb)
    src = open_scan(path, chunk_size=100)
    with pytest.raises(ColorDepthChanged):
        list(src.chunks(guess_color_depth=True))
    again = np.concatenate([c["red"] for c in src.chunks(guess_color_depth=True)])
    prepass = np.concatenate([c["red"] for c in open_scan(path, chunk_size=100).chunks()])
    np.testing.assert_array_equal(again, prepass)
    np.testing.assert_array_equal(prepass[:350], 0)  # 200 >> 8


def test_formats_that_know_their_colour_never_guess(tmp_path):
    from spherical_fixtures import PTX_FIXTURE

    src = open_scan(PTX_FIXTURE, scan_index=0, chunk_size=5)
    a = [c["red"] for c in src.chunks(guess_color_depth=True)]
    b = [c["red"] for c in src.chunks()]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
