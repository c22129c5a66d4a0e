"""The spherical Parquet, ``results/spherical/{scan}.parquet`` (rule ``spherical``): its
schema and metadata, its writer and its reader (:mod:`cubeseg.io.stores`, which re-exports
these names, has the table of every intermediate file)."""

from __future__ import annotations

import os
import queue
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from cubeseg.io.storebase import _dtype_name, _numpy_dtype, arrow_to_numpy, invalid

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
    scan: str, source: Any, *, origin: Sequence[float], yaw_deg: float, color: str,
    version: str, min_range: float,
) -> dict[str, str]:  # fmt: skip
    """The key-value metadata known before the points are read (``cubeseg.*`` keys) of the
    scan ``scan`` read from ``source`` (an opened :class:`cubeseg.io.source.ScanSource`: its
    ``path``, ``pose``, ``format`` and ``scan_index``).

    :meth:`SphericalWriter.close` adds ``cubeseg.source_sha256``, ``cubeseg.n_points`` and
    ``cubeseg.n_valid``.
    """
    import json

    return {
        "cubeseg.scan": str(scan),
        "cubeseg.source": str(source.path),
        "cubeseg.origin": json.dumps(list(origin)),
        "cubeseg.yaw_deg": repr(float(yaw_deg)),
        "cubeseg.pose": json.dumps(source.pose),
        "cubeseg.color": color,
        "cubeseg.version": version,
        "cubeseg.format": source.format,
        "cubeseg.scan_index": str(source.scan_index),
        "cubeseg.min_range": repr(float(min_range)),
    }


def parquet_row_groups(path: str | os.PathLike[str]) -> int:
    """The number of row groups of a Parquet file (from its footer)."""
    return pq.read_metadata(path).num_row_groups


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


def parquet_metadata(path: str | os.PathLike[str]) -> dict[str, str]:
    """A Parquet file's key-value metadata, decoded (Arrow's own ``ARROW:*`` keys left out),
    from its footer. Raises what pyarrow raises for a missing or corrupt file."""
    raw = pq.read_schema(str(path)).metadata or {}
    return {k.decode(): v.decode() for k, v in raw.items() if not k.startswith(b"ARROW")}


def parquet_num_rows(path: str | os.PathLike[str]) -> int:
    """A Parquet file's number of rows, from its footer (pyarrow's errors as they are)."""
    return int(pq.read_metadata(str(path)).num_rows)
