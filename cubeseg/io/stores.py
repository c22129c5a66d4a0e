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
import queue
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cubeseg.errors import FormatError

__all__ = [
    "COLUMN_TYPES",
    "FACES_FORMAT",
    "GROUND_SCHEMA",
    "READER_KEYS",
    "PARQUET_COMPRESSION",
    "ROW_GROUP_SIZE",
    "FacesStore",
    "FacesWriter",
    "SphericalFile",
    "SphericalWriter",
    "check_predictions_match",
    "create_faces",
    "create_predictions",
    "finish_store",
    "invalid",
    "open_face_images",
    "open_faces",
    "open_predictions",
    "open_spherical",
    "read_ground",
    "spherical_metadata",
    "spherical_schema",
    "write_ground_file",
]

# --------------------------------------------------------------------------------------------
# the one wording of a bad file
# --------------------------------------------------------------------------------------------

#: File kind -> (what it is, the rule that writes it).
KINDS: dict[str, tuple[str, str]] = {
    "spherical": ("the spherical Parquet", "spherical"),
    "faces": ("a faces store (Zarr v3)", "cubemap"),
    "predictions": ("a predictions store (Zarr v3)", "infer"),
    "ground": ("the ground Parquet", "ground"),
    "labeled": ("a labelled LAS/LAZ", "reproject"),
}


def invalid(kind: str, path: str | os.PathLike[str], problem: str) -> FormatError:
    """The FormatError of a ``kind`` file at ``path`` that is not what its section describes.

    >>> str(invalid("faces", "results/faces/a.zarr", "array 'rgb' is missing"))
    "results/faces/a.zarr: array 'rgb' is missing; expected a faces store (Zarr v3) written \
by the 'cubemap' rule. Delete it and rerun that rule."
    """
    what, rule = KINDS[kind]
    return FormatError(
        f"{path}: {problem}; expected {what} written by the '{rule}' rule. "
        "Delete it and rerun that rule."
    )


def _open_group(kind: str, path: str | os.PathLike[str]) -> Any:
    import zarr

    try:
        # the arrays' own metadata, not the consolidated copy: always what is on disk
        return zarr.open_group(str(path), mode="r", use_consolidated=False)
    except Exception as exc:  # zarr raises several types for a missing or corrupt store
        raise invalid(kind, path, f"cannot be opened as a Zarr group ({exc})") from exc


def _require(kind: str, group: Any, path: Any, names: Sequence[str], hint: str = "") -> None:
    have = set(group.array_keys())
    missing = [n for n in names if n not in have]
    if missing:
        raise invalid(
            kind, path,
            f"array(s) {', '.join(map(repr, missing))} missing (found "
            f"{', '.join(sorted(have)) or 'none'}){hint}",
        )  # fmt: skip


def _coordinates(
    root: Any, faces: Sequence[str], yaws: Sequence[float], *, channel: bool = True
) -> None:
    """The coordinate arrays of a store's image dimensions: ``face`` (the face names),
    ``view`` (the yaw offsets in degrees) and, with ``channel``, ``channel`` (red, green,
    blue), so that xarray selects by name (``ds.sel(face="px", view=0.0)``)."""
    coords = [
        ("face", np.array(list(faces), dtype=object)),
        ("view", np.asarray(list(yaws), dtype=np.float64)),
    ]
    if channel:
        coords.append(("channel", np.array(["red", "green", "blue"], dtype=object)))
    for name, values in coords:
        dtype = str if values.dtype == object else values.dtype
        arr = root.create_array(
            name, shape=values.shape, dtype=dtype, chunks=values.shape, dimension_names=(name,)
        )
        arr[:] = values


def finish_store(path: str | os.PathLike[str]) -> None:
    """Consolidate a finished store's metadata (one read for xarray and other tools).

    Called once its arrays and attributes are final: chunk writes later are fine, changed
    metadata would leave the consolidated copy stale (cubeseg's own readers do not use it).
    """
    import warnings

    import zarr

    with warnings.catch_warnings():
        # zarr-python says consolidated metadata is not yet in the v3 specification; it is
        # what xarray and zarr-python read (xarray warns on a store without it)
        warnings.filterwarnings("ignore", message="Consolidated metadata", category=UserWarning)
        zarr.consolidate_metadata(str(path))


# --------------------------------------------------------------------------------------------
# spherical Parquet: results/spherical/{scan}.parquet (rule spherical)
# --------------------------------------------------------------------------------------------

#: Rows per Parquet row group.
ROW_GROUP_SIZE = 1_000_000
#: Parquet codec: measured fastest end to end (see docs/spherical.md).
PARQUET_COMPRESSION = "none"

#: Column name -> Arrow type, in file order; optional columns appear only when present.
COLUMN_TYPES: dict[str, pa.DataType] = {
    "point_id": pa.uint64(),
    "x": pa.float64(),
    "y": pa.float64(),
    "z": pa.float64(),
    "range": pa.float32(),
    "azimuth": pa.float32(),
    "polar": pa.float32(),
    "red": pa.uint8(),
    "green": pa.uint8(),
    "blue": pa.uint8(),
    "intensity": pa.float32(),
    "valid": pa.bool_(),
    "gt_label": pa.uint8(),
    "tree_id": pa.int32(),
    "row_index": pa.int32(),
    "column_index": pa.int32(),
}
#: Columns present only when the scan has them.
OPTIONAL_COLUMNS = ("intensity", "gt_label", "tree_id", "row_index", "column_index")
_FLOATS = (pa.float32(), pa.float64())


def spherical_schema(fields: Sequence[str]) -> pa.Schema:
    """Arrow schema of the spherical Parquet for a source with the given chunk ``fields``."""
    names = [c for c in COLUMN_TYPES if c not in OPTIONAL_COLUMNS or c in fields]
    return pa.schema([pa.field(n, COLUMN_TYPES[n], nullable=False) for n in names])


def spherical_metadata(
    *, scan: str, source: Path, origin: Sequence[float], yaw_deg: float,
    pose: Mapping[str, Any] | None, color: str, version: str, format: str, scan_index: int,
    min_range: float,
) -> dict[str, str]:  # fmt: skip
    """The key-value metadata known before the points are read (``cubeseg.*`` keys).

    :meth:`SphericalWriter.close` adds ``cubeseg.source_sha256``, ``cubeseg.n_points`` and
    ``cubeseg.n_valid``.
    """
    import json

    return {
        "cubeseg.scan": str(scan),
        "cubeseg.source": str(source),
        "cubeseg.origin": json.dumps(list(origin)),
        "cubeseg.yaw_deg": repr(float(yaw_deg)),
        "cubeseg.pose": json.dumps(pose),
        "cubeseg.color": color,
        "cubeseg.version": version,
        "cubeseg.format": format,
        "cubeseg.scan_index": str(scan_index),
        "cubeseg.min_range": repr(float(min_range)),
    }


def to_arrow(values: np.ndarray, type_: pa.DataType) -> pa.Array:
    """Arrow array of a numpy array: a zero-copy view (numeric) or bit-packed (bool).

    ``pa.array`` is avoided: it copies float64 here, and its first call imports pandas
    (measured 0.15 s per process) to check whether the input is a pandas object.
    """
    if type_ == pa.bool_():
        bits = np.packbits(np.asarray(values, dtype=np.bool_), bitorder="little")
        return pa.Array.from_buffers(type_, len(values), [None, pa.py_buffer(bits)])
    values = np.ascontiguousarray(values, dtype=type_.to_pandas_dtype())
    return pa.Array.from_buffers(type_, len(values), [None, pa.py_buffer(values)])


class SphericalWriter:
    """Write record batches as row groups of exactly ROW_GROUP_SIZE rows, in a background thread.

    Parquet encoding releases the GIL, so it overlaps with reading and computing
    the next chunk; at most ``_QUEUE_DEPTH`` batches wait in memory.
    """

    _QUEUE_DEPTH = 2

    def __init__(
        self,
        path: Path,
        schema: pa.Schema,
        compression: str,
        to_batch: Callable[[Any], pa.RecordBatch],
    ) -> None:
        self.to_batch = to_batch
        self.writer = pq.ParquetWriter(
            path,
            schema,
            compression=compression,
            use_dictionary=False,
            write_batch_size=131_072,
            # min/max only where row groups (scan-order blocks) can be told apart by them:
            # point_id and azimuth (a row group is a sector of columns). On the other columns
            # every row group spans the whole range, and their statistics cost a third of
            # the writer's CPU (measured: 0.86 vs 0.57 s user for 20 M rows).
            write_statistics=[c for c in ("point_id", "azimuth") if c in schema.names],
            store_schema=False,  # every type is native Parquet; keeps key-value metadata visible
        )
        self.schema = schema
        self.pending: list[pa.RecordBatch] = []
        self.pending_rows = 0
        self.row_groups = 0
        self._queue: queue.Queue[Any] = queue.Queue(self._QUEUE_DEPTH)
        self._error: BaseException | None = None
        self._aborted = False
        self._thread = threading.Thread(target=self._run, name="parquet-writer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        # On a failure the thread records it and ends at once (it never waits for another
        # item: the failure may come after the end marker, in the last flush); the
        # producer's _put sees the error or the ended thread instead of blocking.
        try:
            while (item := self._queue.get()) is not None:
                self._add(self.to_batch(item))
            if self.pending_rows and not self._aborted:
                table = pa.Table.from_batches(self.pending, schema=self.schema)
                self.writer.write_table(table, row_group_size=ROW_GROUP_SIZE)
                self.row_groups += 1
            self.pending = []
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
            self._error = exc
            self.pending = []

    def _add(self, batch: pa.RecordBatch) -> None:
        self.pending.append(batch)
        self.pending_rows += batch.num_rows
        if self.pending_rows >= ROW_GROUP_SIZE:
            table = pa.Table.from_batches(self.pending, schema=self.schema)
            full = (table.num_rows // ROW_GROUP_SIZE) * ROW_GROUP_SIZE
            for start in range(0, full, ROW_GROUP_SIZE):
                self.writer.write_table(
                    table.slice(start, ROW_GROUP_SIZE), row_group_size=ROW_GROUP_SIZE
                )
                self.row_groups += 1
            rest = table.slice(full)
            self.pending = rest.to_batches()
            self.pending_rows = rest.num_rows

    def _put(self, item: Any) -> bool:
        """Queue ``item`` while the thread lives; False once it has ended (never blocks on it)."""
        while self._thread.is_alive():
            try:
                self._queue.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def add(self, item: Any) -> None:
        """Queue one item for ``to_batch`` and writing (blocks while the queue is full)."""
        if self._error is None and self._put(item):
            return
        self._raise()

    def _raise(self) -> None:
        if self._error is not None:
            raise self._error
        raise RuntimeError("the Parquet writer thread ended before the end of the scan")

    def finish(self) -> None:
        """Wait until every queued item is written; re-raise a failure of the thread."""
        self._put(None)
        self._thread.join()
        if self._error is not None:
            raise self._error

    def close(self, metadata: dict[str, str]) -> None:
        self.finish()
        self.writer.add_key_value_metadata(metadata)
        self.writer.close()

    def abort(self) -> None:
        """Stop the thread (dropping what is queued) and close the file; never raises."""
        self._aborted = True
        while True:  # empty the queue so that the end marker fits
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        self._put(None)
        self._thread.join()
        try:
            self.writer.close()
        except OSError:  # the file is removed by the caller's atomic_output anyway
            pass


@dataclass
class SphericalFile:
    """A spherical Parquet, opened and checked by :func:`open_spherical`.

    Attributes
    ----------
    path
        The file.
    parquet
        The open :class:`pyarrow.parquet.ParquetFile`.
    metadata
        Its ``cubeseg.*`` key-value metadata (``cubeseg.scan``, ``cubeseg.origin``, ...).
    n_points
        Rows (one per point of the scan, valid or not).
    """

    path: Path
    parquet: pq.ParquetFile
    metadata: dict[str, str]
    n_points: int

    @property
    def names(self) -> list[str]:
        return list(self.parquet.schema_arrow.names)

    def read(
        self, columns: Sequence[str], *, xyz: bool = False, chunk_size: int = 1 << 21
    ) -> dict[str, np.ndarray]:
        """Read whole columns as numpy arrays, filled a batch of row groups at a time.

        Arrow holds one batch of about ``chunk_size`` rows at a time (its memory pool keeps
        what it once held, so reading whole columns would keep their size in the process),
        and pandas is never imported (``Array.to_numpy`` would: about 1 s). With ``xyz``
        the columns ``x``, ``y``, ``z`` (among ``columns``) come as one ``(N, 3)`` float64
        array ``"xyz"`` (C order) instead, the layout the point-cloud stages use.
        """
        columns = list(columns)
        schema = self.parquet.schema_arrow
        n = self.n_points
        packed = ("x", "y", "z") if xyz else ()
        if xyz and not set(packed) <= set(columns):
            raise ValueError(f"xyz=True needs x, y and z among the columns, got {columns}")
        out: dict[str, np.ndarray] = {
            c: np.empty(n, dtype=_numpy_dtype(schema.field(c).type))
            for c in columns
            if c not in packed
        }
        if xyz:
            out["xyz"] = np.empty((n, 3), dtype=np.float64)
        done = 0
        try:
            for batch in self.batches(columns, chunk_size):
                m = batch.num_rows
                if done + m > n:
                    done += m
                    break
                for c in columns:
                    values = self.to_numpy(batch.column(c), c)
                    if c in packed:
                        out["xyz"][done : done + m, packed.index(c)] = values
                    else:
                        out[c][done : done + m] = values
                done += m
        except (OSError, pa.ArrowException) as exc:
            raise invalid("spherical", self.path, f"reading failed ({exc})") from exc
        if done != n:
            raise invalid(
                "spherical", self.path,
                f"its row groups hold {'more' if done > n else 'fewer'} rows than its "
                f"metadata's {n}",
            )  # fmt: skip
        return out

    def batches(self, columns: Sequence[str], chunk_size: int) -> Iterator[Any]:
        """Yield record batches / tables of about ``chunk_size`` rows, whole row groups if possible.

        Consecutive small row groups are read together (``read_row_groups`` is faster than
        ``iter_batches``); a row group larger than ``2 * chunk_size`` is sliced with
        ``iter_batches`` so that memory stays bounded whatever the writer's row groups.
        """
        pf, columns = self.parquet, list(columns)
        meta = pf.metadata
        group: list[int] = []
        rows = 0
        for i in range(meta.num_row_groups):
            r = meta.row_group(i).num_rows
            if r > 2 * chunk_size:
                if group:
                    yield pf.read_row_groups(group, columns=columns)
                    group, rows = [], 0
                yield from pf.iter_batches(batch_size=chunk_size, row_groups=[i], columns=columns)
                continue
            if group and rows + r > chunk_size:
                yield pf.read_row_groups(group, columns=columns)
                group, rows = [], 0
            group.append(i)
            rows += r
        if group:
            yield pf.read_row_groups(group, columns=columns)

    def to_numpy(self, arr: Any, name: str) -> np.ndarray:
        """Arrow (chunked) array -> numpy without pandas (:func:`arrow_to_numpy`)."""
        return arrow_to_numpy(arr, "spherical", self.path, name)

    def intensity_limits(self) -> tuple[float, float] | None:
        """Finite (min, max) of the ``intensity`` column, None without one."""
        if "intensity" not in self.names:
            return None
        v = self.read(["intensity"])["intensity"].astype(np.float64)
        v = v[np.isfinite(v)]
        return (float(v.min()), float(v.max())) if v.size else None


def open_spherical(
    path: str | os.PathLike[str],
    *,
    columns: Sequence[str] = ("x", "y", "z", "range", "valid"),
    memory_map: bool = False,
) -> SphericalFile:
    """Open a spherical Parquet and check that it has ``columns`` with their types.

    The types are those of :data:`COLUMN_TYPES`; a float column may also be stored in the
    other float width. Raises :class:`~cubeseg.errors.FormatError` (see :func:`invalid`).
    """
    path = Path(path)
    try:
        pf = pq.ParquetFile(path, memory_map=memory_map)
    except Exception as exc:  # pyarrow raises ArrowInvalid / OSError
        raise invalid("spherical", path, f"cannot be read as Parquet ({exc})") from exc
    schema = pf.schema_arrow
    missing = [c for c in columns if c not in schema.names]
    if missing:
        raise invalid(
            "spherical", path,
            f"column(s) {', '.join(missing)} missing (found {', '.join(sorted(schema.names))})",
        )  # fmt: skip
    for name in schema.names:
        want = COLUMN_TYPES.get(name)
        found = schema.field(name).type
        if want is None or found == want or (want in _FLOATS and found in _FLOATS):
            continue
        raise invalid(
            "spherical", path,
            f"column {name!r} has type {_dtype_name(found)}; expected {_dtype_name(want)}",
        )  # fmt: skip
    raw = schema.metadata or {}
    meta = {}
    for k, v in raw.items():
        key = k.decode("utf-8", "replace")
        if key.startswith("cubeseg."):
            meta[key] = v.decode("utf-8", "replace")
    return SphericalFile(path=path, parquet=pf, metadata=meta, n_points=int(pf.metadata.num_rows))


def _numpy_dtype(t: Any) -> np.dtype:
    return np.dtype({"double": "float64", "float": "float32"}.get(str(t), str(t)))


def _dtype_name(t: pa.DataType) -> str:
    return {"double": "float64", "float": "float32"}.get(str(t), str(t))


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


def arrow_to_numpy(arr: Any, kind: str, path: str | os.PathLike[str], name: str) -> np.ndarray:
    """Arrow (chunked) array -> numpy, without pandas (``Array.to_numpy`` imports it: ~1 s).

    A one-chunk array becomes a read-only view of Arrow's buffer; several chunks are
    concatenated. A column with nulls is refused (:func:`invalid` with ``kind`` and ``path``):
    the stores mark missing values with NaN or flags, never with nulls.
    """
    if hasattr(arr, "chunks"):  # ChunkedArray
        parts = [arrow_to_numpy(c, kind, path, name) for c in arr.chunks]
        if len(parts) == 1:
            return parts[0]
        return np.concatenate(parts) if parts else np.empty(0, dtype=_numpy_dtype(arr.type))
    if arr.null_count:
        raise invalid(
            kind, path,
            f"column {name!r} has {arr.null_count} nulls; cubeseg's files hold none (missing "
            "values are NaN or flags): rewrite it with the rule that makes it",
        )  # fmt: skip
    n, off = len(arr), arr.offset
    buf = arr.buffers()[1]
    if str(arr.type) == "bool":
        bits = np.frombuffer(buf, dtype=np.uint8, count=(off + n + 7) // 8)
        return np.unpackbits(bits, bitorder="little")[off : off + n].view(np.bool_)
    dtype = _numpy_dtype(arr.type)
    return np.frombuffer(buf, dtype=dtype, count=n, offset=off * dtype.itemsize)


def read_ground(path: str | os.PathLike[str], n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """``(ground, height_m)`` of a ground Parquet, checked to hold ``n_points`` rows."""
    try:
        table = pq.ParquetFile(path).read(columns=["ground", "height_m"])
        missing = [c for c in ("ground", "height_m") if c not in table.column_names]
        if missing:
            raise KeyError(f"no column {', '.join(missing)}")
    except (OSError, pa.ArrowInvalid, KeyError) as exc:
        raise invalid("ground", path, f"cannot read the columns ground, height_m ({exc})") from exc
    if table.num_rows != n_points:
        raise invalid(
            "ground", path,
            f"it has {table.num_rows} rows but the scan {n_points} points (out of step)",
        )  # fmt: skip
    ground = arrow_to_numpy(table.column("ground"), "ground", path, "ground").astype(bool)
    height = arrow_to_numpy(table.column("height_m"), "ground", path, "height_m")
    height = height.astype(np.float32)
    return ground, height
