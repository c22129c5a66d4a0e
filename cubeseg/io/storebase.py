"""The parts every intermediate file shares (:mod:`cubeseg.io.stores`): the one wording of
a bad file (:func:`invalid`), the Zarr group opener and its checks, the coordinate arrays,
the consolidation of a finished store, and Arrow arrays as numpy."""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import pyarrow as pa

from cubeseg.errors import FormatError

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


def _numpy_dtype(t: Any) -> np.dtype:
    return np.dtype({"double": "float64", "float": "float32"}.get(str(t), str(t)))


def _dtype_name(t: pa.DataType) -> str:
    return {"double": "float64", "float": "float32"}.get(str(t), str(t))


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


def zarr_contents(
    path: str | os.PathLike[str], *, show_values: int, ignore_warning: str | None = None
) -> dict[str, Any]:
    """What a Zarr group holds: ``names`` (its arrays, sorted), ``arrays`` (per array its
    ``shape``, ``dtype``, ``chunks``, ``dimensions`` and, for a 1-D array of at most
    ``show_values`` values, a coordinate, its ``values``), ``attributes`` and
    ``zarr_format``. Warnings matching ``ignore_warning`` are ignored; a group that cannot
    be opened raises what zarr raises."""
    import warnings

    import zarr

    with warnings.catch_warnings():
        if ignore_warning is not None:
            warnings.filterwarnings("ignore", message=ignore_warning)
        group = zarr.open_group(str(path), mode="r")
        names = sorted(group.array_keys())
        arrays = {}
        for n in names:
            a = group[n]
            arrays[n] = {
                "shape": list(a.shape),
                "dtype": str(a.dtype),
                "chunks": list(a.chunks),
                "dimensions": list(getattr(a.metadata, "dimension_names", None) or []),
            }
            if a.ndim == 1 and a.shape[0] <= show_values:  # a coordinate: face names, views
                arrays[n]["values"] = [v.item() if hasattr(v, "item") else v for v in a[:]]
        attrs = {k: v for k, v in group.attrs.asdict().items()}
    return {"names": names, "arrays": arrays, "attributes": attrs,
            "zarr_format": group.metadata.zarr_format}  # fmt: skip
