"""The intermediate files that pass between rules: one schema, one opener, one writer each.

Each section owns one file: what it holds (columns or arrays, dtypes, attributes), the
``open_...`` that validates a file and the ``create_...``/``write_...`` that makes it. Every
stage goes through these; a file that is not what its section describes raises
:class:`~cubeseg.errors.FormatError` in one wording (:func:`invalid`): the path, what is
wrong, which file was expected, and the rule to rerun.

========================  ==================================  ==========================
file                      written by (rule)                   section
========================  ==================================  ==========================
spherical Parquet         ``spherical``                       :func:`open_spherical`
faces store (Zarr v3)     ``cubemap``                         :func:`open_faces`
predictions store (Zarr)  ``infer``, ``color_baseline_predict``  :func:`open_predictions`
ground Parquet            ``ground``                          :func:`read_ground`
labelled LAZ              ``reproject``, ``threedfin``        :mod:`cubeseg.io.lasout`
========================  ==================================  ==========================

The schemas are documented in docs/spherical.md, docs/projection.md, docs/segmentation.md
and docs/ground.md.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

__all__ = [
    "COLUMN_TYPES",
    "FACES_FORMAT",
    "GROUND_SCHEMA",
    "KINDS",
    "OPTIONAL_COLUMNS",
    "READER_KEYS",
    "PARQUET_COMPRESSION",
    "ROW_GROUP_SIZE",
    "FacesStore",
    "FacesWriter",
    "SphericalFile",
    "SphericalWriter",
    "arrow_to_numpy",
    "check_predictions_match",
    "create_faces",
    "create_predictions",
    "finish_store",
    "invalid",
    "open_face_images",
    "open_faces",
    "open_predictions",
    "open_spherical",
    "parquet_metadata",
    "parquet_num_rows",
    "parquet_row_groups",
    "zarr_contents",
    "read_ground",
    "spherical_metadata",
    "spherical_schema",
    "to_arrow",
    "write_ground_file",
]
from cubeseg.io.spherical_store import (
    COLUMN_TYPES,
    OPTIONAL_COLUMNS,
    PARQUET_COMPRESSION,
    ROW_GROUP_SIZE,
    SphericalFile,
    SphericalWriter,
    open_spherical,
    parquet_metadata,
    parquet_num_rows,
    parquet_row_groups,
    spherical_metadata,
    spherical_schema,
    to_arrow,
)
from cubeseg.io.storebase import (
    KINDS,
    _coordinates,
    _open_group,
    _require,
    arrow_to_numpy,
    finish_store,
    invalid,
    zarr_contents,
)

# --------------------------------------------------------------------------------------------
# faces store: results/faces/{scan}.zarr (rule cubemap)
# --------------------------------------------------------------------------------------------

#: Per-point arrays (V, N) on disk: the face (-1: none) and the pixel of every point in
#: every view. Named apart from the image dimension ``face`` and its coordinate array.
FACES_POINT_ARRAYS: tuple[tuple[str, str], ...] = (("point_face", "int8"), ("point_pixel", "int32"))
#: The key :func:`open_faces` gives an array under -> its name on disk.
READER_KEYS: dict[str, str] = {"face": "point_face", "pixel": "point_pixel"}
#: Attribute ``format`` of a faces store (2: per-point arrays renamed, coordinate arrays).
FACES_FORMAT = "cubeseg-faces-2"
_IMAGE_DIMS = ("view", "face", "row", "col")
#: The image arrays (V, F, S, S[, 3]) of a faces store, those that may be absent included.
_IMAGE_ARRAYS = ("rgb", "point_index", "depth", "count", "gt_mask", "intensity")


@dataclass
class FacesWriter:
    """A faces store being written: the per-point arrays exist, the images come at the end,
    then :meth:`finish` writes the attributes and coordinates and consolidates."""

    root: Any
    face: Any
    pixel: Any
    compressor: Any
    path: Path

    def finish(self, attrs: Mapping[str, Any]) -> None:
        """Write the store's attributes (``faces`` and ``yaw_offsets_deg`` among them), its
        coordinate arrays ``face``, ``view`` and ``channel``, and consolidate the metadata."""
        self.root.attrs.update({**attrs, "format": FACES_FORMAT})
        _coordinates(self.root, attrs["faces"], attrs["yaw_offsets_deg"])
        finish_store(self.path)

    def write_points(self, sl: tuple[int, slice], face: np.ndarray, pixel: np.ndarray) -> None:
        """Store one batch of points' face and pixel for one view."""
        self.face[sl] = face
        self.pixel[sl] = pixel

    def create_images(
        self, n_views: int, n_faces: int, size: int, *, gt: bool, intensity: bool = False
    ) -> dict[str, Any]:
        """Create the image arrays (V, F, S, S): ``rgb`` (with a channel axis), ``depth``,
        ``point_index``, ``count``, with ``gt`` ``gt_mask`` and with ``intensity``
        ``intensity`` (float32, NaN until written); one chunk per face image."""
        shape, chunks = (n_views, n_faces, size, size), (1, 1, size, size)
        spec = [
            ("rgb", "uint8", 0),
            ("depth", "float32", float("nan")),
            ("point_index", "int64", -1),
            ("count", "uint32", 0),
        ] + ([("gt_mask", "uint8", 0)] if gt else [])
        spec += [("intensity", "float32", float("nan"))] if intensity else []
        arrays = {}
        for name, dtype, fill in spec:
            channel = name == "rgb"
            arrays[name] = self.root.create_array(
                name,
                shape=shape + ((3,) if channel else ()),
                chunks=chunks + ((3,) if channel else ()),
                dtype=dtype,
                fill_value=fill,
                compressors=self.compressor,
                dimension_names=_IMAGE_DIMS + (("channel",) if channel else ()),
            )
        return arrays


def create_faces(path: Path, n_views: int, n_points: int, point_chunk: int) -> FacesWriter:
    """Create a faces store with its per-point arrays (filled with -1).

    The cubemap stage runs this as the first job of its writer thread, so that importing
    zarr (about 0.3 s) overlaps with the first batches' kernels.
    """
    import zarr
    from zarr.codecs import BloscCodec

    comp = BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")
    root = zarr.open_group(str(path), mode="w", zarr_format=3)
    arrays = [
        root.create_array(
            name,
            shape=(n_views, n_points),
            chunks=(1, point_chunk),
            dtype=dtype,
            fill_value=-1,
            compressors=comp,
            dimension_names=("view", "point"),
        )
        for name, dtype in FACES_POINT_ARRAYS
    ]
    return FacesWriter(root=root, face=arrays[0], pixel=arrays[1], compressor=comp, path=path)


class FacesStore(Mapping[str, Any]):
    """A faces store opened by :func:`open_faces`: its Zarr arrays by key, and ``attrs``.

    The keys are the names on disk except for the per-point arrays, which keep the keys
    ``face`` and ``pixel`` (:data:`READER_KEYS`; on disk ``point_face``, ``point_pixel``).
    The coordinate arrays (``face``, ``view``, ``channel``, for xarray) are not among them.
    """

    def __init__(self, group: Any) -> None:
        self.group = group
        disk = set(group.array_keys())
        on_disk = {v: k for k, v in READER_KEYS.items()}
        coords = {"face", "view", "channel"}
        self._keys = sorted(on_disk.get(n, n) for n in disk if n not in coords)

    @property
    def attrs(self) -> Any:
        return self.group.attrs

    def __getitem__(self, key: str) -> Any:
        if key not in self._keys:
            raise KeyError(key)
        return self.group[READER_KEYS.get(key, key)]

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys)

    def __len__(self) -> int:
        return len(self._keys)


def _no_intensity(group: Any) -> str:
    """Why a faces store has no ``intensity`` array (the problem for :func:`invalid`)."""
    if group.attrs.get("has_intensity") is False:
        return (
            "array 'intensity' missing: its scan has no intensity (the spherical Parquet had "
            "no 'intensity' column, so the cubemap rule wrote none); a model that needs "
            "intensity cannot segment this scan"
        )
    return (
        "array 'intensity' missing (a store of an older cubeseg, written before faces stores "
        "held the intensity of scans that have one)"
    )


def open_faces(
    path: str | os.PathLike[str], arrays: Sequence[str] = ("rgb", "point_index")
) -> FacesStore:
    """Open a faces store that holds ``arrays`` (keys of :class:`FacesStore`).

    The image arrays present among ``rgb`` (V, F, S, S, 3), ``point_index``, ``depth``,
    ``count``, ``gt_mask``, ``intensity`` (V, F, S, S) must agree in shape, and the
    per-point ``face`` and ``pixel`` (V, N; on disk ``point_face``, ``point_pixel``) with
    each other. ``intensity`` exists only for scans with intensity (attribute
    ``has_intensity``); asking for it in a store without it says why. Raises FormatError
    (see :func:`invalid`).
    """
    group = _open_group("faces", path)
    disk = set(group.array_keys())
    old = " (a store of an older cubeseg, whose per-point arrays were 'face' and 'pixel')"
    hint = old if "pixel" in disk and "point_pixel" not in disk else ""
    wanted = [READER_KEYS.get(n, n) for n in arrays if n != "intensity"]
    _require("faces", group, path, wanted, hint)
    if "intensity" in arrays and "intensity" not in disk:
        raise invalid("faces", path, _no_intensity(group))
    group = FacesStore(group)
    have = set(group)
    if "rgb" in have:
        rgb = group["rgb"]
        if rgb.ndim != 5 or rgb.shape[-1] != 3 or rgb.shape[2] != rgb.shape[3]:
            raise invalid("faces", path, f"'rgb' has shape {rgb.shape}, not (V, F, S, S, 3)")
    images = [n for n in _IMAGE_ARRAYS if n in have]
    shapes = {n: tuple(group[n].shape[:4]) for n in images}
    if len(set(shapes.values())) > 1:
        listed = ", ".join(f"{n} {s}" for n, s in shapes.items())
        raise invalid("faces", path, f"the image arrays disagree in shape ({listed})")
    if {"face", "pixel"} <= have and tuple(group["face"].shape) != tuple(group["pixel"].shape):
        raise invalid(
            "faces", path,
            f"'point_face' has shape {tuple(group['face'].shape)} but 'point_pixel' "
            f"{tuple(group['pixel'].shape)}",
        )  # fmt: skip
    if "faces" in group.attrs and images:
        n_faces = shapes[images[0]][1]
        if len(group.attrs["faces"]) != n_faces:
            raise invalid(
                "faces", path,
                f"attribute 'faces' lists {len(group.attrs['faces'])} faces but the arrays "
                f"hold {n_faces}",
            )  # fmt: skip
    return group


def open_face_images(faces_zarr: str | os.PathLike[str]) -> tuple[FacesStore, Any, Any]:
    """Open a faces store for reading its images: ``(store, rgb, point_index)``.

    ``rgb`` (V, F, S, S, 3) and ``point_index`` (V, F, S, S) are returned as lazy Zarr
    arrays (read a face at a time).
    """
    group = open_faces(faces_zarr, ("rgb", "point_index"))
    return group, group["rgb"], group["point_index"]


def check_faces_match_spherical(faces: Any, faces_path: Any, spherical: SphericalFile) -> None:
    """Raise FormatError unless the faces store was made from this spherical Parquet."""
    n_views = int(faces["face"].shape[0])
    if tuple(faces["face"].shape) != (n_views, spherical.n_points):
        raise invalid(
            "faces", faces_path,
            f"its per-point arrays have shape {tuple(faces['face'].shape)} but the spherical "
            f"Parquet {spherical.path} has {spherical.n_points} points",
        )  # fmt: skip
    scan_pq, scan_f = spherical.metadata.get("cubeseg.scan"), faces.attrs.get("scan")
    if scan_pq is not None and scan_f is not None and scan_pq != scan_f:
        raise invalid(
            "faces", faces_path,
            f"it is of scan {scan_f!r} but the spherical Parquet {spherical.path} of scan "
            f"{scan_pq!r}",
        )  # fmt: skip
    sha_pq, sha_f = (
        spherical.metadata.get("cubeseg.source_sha256"),
        faces.attrs.get("source_sha256"),
    )
    if sha_pq and sha_f and sha_pq != sha_f:
        raise invalid(
            "faces", faces_path,
            f"it comes from a scan file of sha256 {sha_f[:12]}... but the spherical Parquet "
            f"{spherical.path} from one of sha256 {sha_pq[:12]}...",
        )  # fmt: skip


# --------------------------------------------------------------------------------------------
# predictions store: results/predictions/{model}/{scan}.zarr (rules infer, color_baseline_predict)
# --------------------------------------------------------------------------------------------

#: Attributes a predictions store repeats from its faces store, to check they belong together.
SHARED_ATTRS = ("scan", "face_size", "faces", "yaw_offsets_deg")


def create_predictions(
    out_path: str | os.PathLike[str],
    faces: Any,
    faces_zarr: str | os.PathLike[str],
    **attrs: Any,
) -> Any:
    """Create a predictions store at ``out_path`` and return its empty ``prob`` array.

    ``prob`` has the faces store's (V, F, S, S) shape (dimensions ``view, face, row,
    col``), one chunk per face image, float32 and NaN until written. The store's attributes
    repeat the faces store's geometry (``faces``, ``yaw_offsets_deg``, ``face_size``,
    ``scan``, ``source_sha256``), so that reprojection can check the two belong together,
    plus the given ``attrs`` (the model's description); the coordinate arrays ``face`` and
    ``view`` are those of the faces store. The metadata is consolidated
    here: writing ``prob``'s values later does not change it.
    """
    import zarr

    n_views, n_faces, s = (int(v) for v in faces["point_index"].shape[:3])
    src = dict(faces.attrs)
    root = zarr.open_group(str(out_path), mode="w", zarr_format=3)
    prob = root.create_array(
        "prob",
        shape=(n_views, n_faces, s, s),
        chunks=(1, 1, s, s),
        dtype="float32",
        fill_value=math.nan,
        dimension_names=_IMAGE_DIMS,
    )
    root.attrs.update(
        {
            **attrs,
            "faces": list(src.get("faces", [])),
            "yaw_offsets_deg": list(src.get("yaw_offsets_deg", [])),
            "face_size": int(src.get("face_size", s)),
            "scan": str(src.get("scan", Path(faces_zarr).stem)),
            "source_sha256": str(src.get("source_sha256", "")),
        }
    )
    names = list(src.get("faces", [])) or [f"face{i}" for i in range(n_faces)]
    yaws = list(src.get("yaw_offsets_deg", [])) or [float(i) for i in range(n_views)]
    _coordinates(root, names, yaws, channel=False)
    finish_store(out_path)
    return prob


def _attr(attrs: Mapping[str, Any], key: str) -> Any:
    value = attrs.get(key)
    if isinstance(value, tuple):
        value = list(value)
    return value


def check_predictions_match(
    pred: Any, pred_path: Any, faces: Any, faces_path: Any, *, attributes: bool = True
) -> None:
    """Raise FormatError unless the predictions store was made from this faces store.

    ``prob`` must have the shape of the faces' images; with ``attributes``, the
    :data:`SHARED_ATTRS` must be present in both and equal.
    """
    image = next(n for n in ("point_index", "depth", "rgb") if n in faces)
    want = tuple(faces[image].shape[:4])
    problems = []
    if tuple(pred["prob"].shape) != want:
        problems.append(f"'prob' has shape {tuple(pred['prob'].shape)}, the faces' images {want}")
    fa, pa_ = dict(faces.attrs), dict(pred.attrs)
    for key in SHARED_ATTRS if attributes else ():
        a, b = _attr(fa, key), _attr(pa_, key)
        if a is None or b is None:
            problems.append(f"attribute {key!r} missing (faces: {a!r}, predictions: {b!r})")
        elif key == "yaw_offsets_deg":
            if len(a) != len(b) or not np.allclose(
                np.asarray(a, float), np.asarray(b, float), rtol=0, atol=1e-9
            ):
                problems.append(f"{key} differ (faces: {a!r}, predictions: {b!r})")
        elif a != b:
            problems.append(f"{key} differ (faces: {a!r}, predictions: {b!r})")
    if problems:
        raise invalid(
            "predictions", pred_path,
            f"it does not belong to the faces store {faces_path}: " + "; ".join(problems),
        )  # fmt: skip


def open_predictions(
    path: str | os.PathLike[str],
    faces: Any = None,
    faces_path: Any = None,
    *,
    attributes: bool = True,
) -> Any:
    """Open a predictions store (array ``prob``, (V, F, S, S) float32); return its group.

    With ``faces`` (an open faces store) it must belong to it
    (:func:`check_predictions_match`).
    """
    group = _open_group("predictions", path)
    _require("predictions", group, path, ("prob",))
    if group["prob"].ndim != 4:
        raise invalid(
            "predictions", path, f"'prob' has shape {group['prob'].shape}, not (V, F, S, S)"
        )
    if faces is not None:
        check_predictions_match(group, path, faces, faces_path, attributes=attributes)
    return group


# --------------------------------------------------------------------------------------------
# ground Parquet: results/ground/{scan}.parquet (rule ground)
# --------------------------------------------------------------------------------------------

#: One row per row of the spherical Parquet.
GROUND_SCHEMA = pa.schema([("ground", pa.bool_()), ("height_m", pa.float32())])
GROUND_FORMAT = "cubeseg-ground-1"


def write_ground_file(
    out_path: str | os.PathLike[str],
    ground: np.ndarray,
    height: np.ndarray,
    *,
    method: str,
    params: Mapping[str, Any],
) -> None:
    """Write the ground Parquet (atomically): the flags, the heights and how they were made."""
    import json

    from cubeseg.io.files import atomic_output

    meta = {
        "cubeseg.format": GROUND_FORMAT,
        "cubeseg.ground_method": method,
        "cubeseg.ground_params": json.dumps(dict(params), sort_keys=True),
        "cubeseg.n_points": str(len(ground)),
        "cubeseg.n_ground": str(int(ground.sum())),
    }
    out = pa.table(
        {"ground": pa.array(ground), "height_m": pa.array(height)}, schema=GROUND_SCHEMA
    ).replace_schema_metadata(meta)
    with atomic_output(out_path) as tmp:
        pq.write_table(out, tmp, compression="zstd")


def read_ground(path: str | os.PathLike[str], n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """``(ground, height_m)`` of a ground Parquet, checked to hold ``n_points`` rows.

    Read a row group at a time into the two arrays (1 and 4 bytes a point): neither a
    whole-file Arrow table nor copies of its columns are made, and Arrow's pool holds one
    row group (:func:`write_ground_file` writes them of 2**20 rows)."""
    names = ("ground", "height_m")
    try:
        pf = pq.ParquetFile(path)
        missing = [c for c in names if c not in pf.schema_arrow.names]
        if missing:
            raise KeyError(f"no column {', '.join(missing)}")
        n = int(pf.metadata.num_rows)
    except (OSError, pa.ArrowInvalid, KeyError) as exc:
        raise invalid("ground", path, f"cannot read the columns ground, height_m ({exc})") from exc
    if n != n_points:
        raise invalid(
            "ground", path,
            f"it has {n} rows but the scan {n_points} points (out of step)",
        )  # fmt: skip
    ground = np.empty(n, dtype=bool)
    height = np.empty(n, dtype=np.float32)
    done = 0
    try:
        for i in range(pf.metadata.num_row_groups):  # iter_batches would buffer the file
            batch = pf.read_row_group(i, columns=list(names))
            m = min(batch.num_rows, n - done)
            for name, out in zip(names, (ground, height), strict=True):
                col = batch.column(name)
                out[done : done + m] = arrow_to_numpy(col, "ground", path, name)[:m]
            done += batch.num_rows
    except (OSError, pa.ArrowInvalid) as exc:
        raise invalid("ground", path, f"cannot read the columns ground, height_m ({exc})") from exc
    if done != n:
        raise invalid("ground", path, f"its row groups hold {done} rows, its footer {n}")
    return ground, height
