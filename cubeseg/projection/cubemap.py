"""Cube-map projection of a spherical scan (paper Eq. 4-7 and section 2.1.3).

A scan in the spherical Parquet contract (``results/spherical/{scan}.parquet``) is
projected onto the faces of a cube centred on the scanner, one cube per yaw offset
("view"). Each face is rendered as the image a 90 degree pinhole camera at the scanner
looking along the face axis would see, keeping the *nearest* point of every pixel. The
result is the Faces Zarr v3 store (``results/faces/{scan}.zarr``) plus PNG previews.

Face geometry (see ``docs/projection.md``)
------------------------------------------
For a view with yaw offset ``a`` the points are first rotated by ``-a`` about z, so the
``px`` face of that view looks along azimuth ``a``. The face of a point is the axis of the
largest absolute component, ties broken x before y before z (the first maximum), and the
sign picks ``p``/``n``. With ``m`` that largest absolute component (Eq. 4) and the camera
basis (forward, right, up) of the face, the normalised plane coordinates are
``u = (p . right) / m`` and ``v = (p . up) / m`` (Eq. 5-7), both in [-1, 1], and the pixel is
``col = floor((u + 1) / 2 * S)``, ``row = floor((1 - v) / 2 * S)`` clamped to ``[0, S - 1]``
(u = +1 / v = -1 exactly fall in the last column / row).

=====  =========  =========  =========
face   forward    right      up
=====  =========  =========  =========
px     +x         -y         +z
nx     -x         +y         +z
py     +y         +x         +z
ny     -y         -x         +z
pz     +z         +y         +x
nz     -z         -y         +x
=====  =========  =========  =========

In every basis ``right = forward x up``, i.e. ``right x up = -forward``: the images are
upright and not mirrored (a real camera, not a view from behind the cube face).
"""

from __future__ import annotations

import collections
import contextlib
import importlib
import json
import logging
import math
import os
import sys
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from cubeseg import kernels
from cubeseg.errors import ConfigError, EmptyScanError, FormatError
from cubeseg.io.files import atomic_output

__all__ = [
    "FACE_NAMES",
    "FACE_BASES",
    "DEFAULT_FACES",
    "PANORAMA_TILES",
    "project_to_faces",
    "project_to_panorama",
    "rasterize_nearest",
    "FaceRaster",
    "write_faces",
    "open_face_images",
    "create_prob_store",
]

logger = logging.getLogger(__name__)

#: The six cube faces, in the order of the full face index used internally
#: (``2 * axis + (component < 0)``).
FACE_NAMES: tuple[str, ...] = ("px", "nx", "py", "ny", "pz", "nz")

#: Camera basis of each face: (forward, right, up) unit vectors in scanner coordinates
#: (after the view's yaw rotation). ``right = forward x up`` for every face.
FACE_BASES: dict[str, tuple[tuple[int, int, int], tuple[int, int, int], tuple[int, int, int]]] = {
    "px": ((1, 0, 0), (0, -1, 0), (0, 0, 1)),
    "nx": ((-1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "py": ((0, 1, 0), (1, 0, 0), (0, 0, 1)),
    "ny": ((0, -1, 0), (-1, 0, 0), (0, 0, 1)),
    "pz": ((0, 0, 1), (0, 1, 0), (1, 0, 0)),
    "nz": ((0, 0, -1), (0, -1, 0), (1, 0, 0)),
}

#: The paper's four horizontal faces (the config default).
DEFAULT_FACES: tuple[str, ...] = ("px", "py", "nx", "ny")

#: Equirectangular panorama tiles (``write_faces(projection="panorama")``), named by the
#: azimuth of their centre; each covers 90 degrees of azimuth and elevations -45..45,
#: the same angles as the cube face of that direction (``px``, ``py``, ``nx``, ``ny``).
PANORAMA_TILES: tuple[str, ...] = ("az0", "az90", "az180", "az270")

_REQUIRED_COLUMNS = ("x", "y", "z", "range", "valid", "red", "green", "blue")
_POINT_CHUNK = 1_000_000


_EMPTY_KEY = np.uint64(0xFFFFFFFFFFFFFFFF)
_MAX_POINTS = 0xFFFFFFFF  # point indices are packed into 32 bits of the pixel key


# --------------------------------------------------------------------------------------
# public array API
# --------------------------------------------------------------------------------------


def _check_faces(faces: Sequence[str]) -> tuple[str, ...]:
    if isinstance(faces, str):
        faces = (faces,)
    faces = tuple(faces)
    if not faces:
        raise ConfigError(
            f"projection.faces is empty; expected one or more of {', '.join(FACE_NAMES)}"
        )
    unknown = [f for f in faces if f not in FACE_NAMES]
    if unknown:
        raise ConfigError(
            f"projection.faces has unknown face(s) {unknown}; valid faces are "
            f"{', '.join(FACE_NAMES)} (px = +X ... nz = -Z)"
        )
    if len(set(faces)) != len(faces):
        raise ConfigError(f"projection.faces lists a face twice: {list(faces)}; list each once")
    return faces


def _check_size(face_size: int) -> int:
    if isinstance(face_size, bool) or not isinstance(face_size, int | np.integer):
        raise ConfigError(f"projection.face_size must be an integer, got {face_size!r}")
    if face_size < 8:
        raise ConfigError(f"projection.face_size is {face_size}; expected an integer >= 8")
    if face_size > 46340:  # row * S + col must fit int32
        raise ConfigError(f"projection.face_size is {face_size}; expected at most 46340")
    return int(face_size)


def _face_map(faces: tuple[str, ...]) -> np.ndarray:
    fmap = np.full(6, -1, dtype=np.int8)
    for i, name in enumerate(faces):
        fmap[FACE_NAMES.index(name)] = i
    return fmap


def project_to_faces(
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    valid: np.ndarray,
    *,
    faces: Sequence[str] = DEFAULT_FACES,
    face_size: int = 512,
    yaw_deg: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Assign points to cube faces and face pixels (paper Eq. 4-7).

    Parameters
    ----------
    x, y, z
        Scanner-centred coordinates (m), shape (N,), float64 or float32.
    valid
        Bool (N,); invalid points get face -1.
    faces
        Names of the written faces (subset of :data:`FACE_NAMES`); the returned face is
        an index into this sequence.
    face_size
        Face image side S in pixels.
    yaw_deg
        Yaw offset of the view: points are rotated by ``-yaw_deg`` about z first.

    Returns
    -------
    face : numpy.ndarray
        int8 (N,): index into ``faces``, or -1 for an invalid or non-finite point, a point
        at the origin, or a point whose cube face is not written.
    pixel : numpy.ndarray
        int32 (N,): ``row * S + col`` (row 0 at the top, col 0 at the left), -1 where face
        is -1.

    Notes
    -----
    Ties of the largest absolute component go to x before y before z (first maximum):
    a point with ``|x| == |y|`` lies on px/nx, one with ``|y| == |z| > |x|`` on py/ny.
    Memory: the two outputs, 5 bytes per point; the kernel runs in parallel
    (:func:`cubeseg.kernels.set_num_threads`).
    """
    faces = _check_faces(faces)
    size = _check_size(face_size)
    x = np.ascontiguousarray(x)
    y = np.ascontiguousarray(y)
    z = np.ascontiguousarray(z)
    valid = np.ascontiguousarray(valid, dtype=np.bool_)
    n = x.shape[0]
    if not (y.shape == z.shape == valid.shape == (n,)) or x.ndim != 1:
        raise ValueError(
            f"x, y, z and valid must be 1-D of one length; got shapes {x.shape}, {y.shape}, "
            f"{z.shape}, {valid.shape}"
        )
    if float(yaw_deg) % 90.0 == 0.0:  # exact quarter turns: no rounding of cos / sin
        cos_a, sin_a = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[
            int(float(yaw_deg) // 90.0) % 4
        ]
    else:
        a = math.radians(float(yaw_deg))
        cos_a, sin_a = math.cos(a), math.sin(a)
    out_face = np.empty(n, dtype=np.int8)
    out_pixel = np.empty(n, dtype=np.int32)
    kernels.assign(x, y, z, valid, cos_a, sin_a, _face_map(faces), size, out_face, out_pixel)
    return out_face, out_pixel


def project_to_panorama(
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    valid: np.ndarray,
    *,
    face_size: int = 512,
    yaw_deg: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Assign points to equirectangular panorama tiles (:data:`PANORAMA_TILES`).

    The panorama's pixels are equal steps of azimuth and elevation (no perspective:
    vertical lines stay vertical, other lines bend), cut into four square tiles of
    ``face_size`` pixels, each 90 degrees of azimuth by elevations -45..45 around the
    direction of the cube face it replaces; column 0 is on the left looking outwards
    (azimuth falling to the right, as on the cube faces), row 0 at +45 degrees. Points
    steeper than 45 degrees are on no tile. Same outputs as :func:`project_to_faces`
    (tile index into :data:`PANORAMA_TILES`, ``row * S + col``), so that the faces
    store, inference and reprojection work unchanged: this is the paper's "panorama"
    alternative, for the ablation.
    """
    size = _check_size(face_size)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    ok = np.asarray(valid, dtype=bool) & np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    ok &= (x != 0) | (y != 0) | (z != 0)
    az = np.degrees(np.arctan2(y, x)) - float(yaw_deg)
    el = np.degrees(np.arctan2(z, np.hypot(x, y)))
    tile = np.floor((az + 45.0) / 90.0) % 4  # tile 0 centred on azimuth 0, 1 on 90...
    rel = (az + 45.0) % 90.0  # 0..90 from the tile's left azimuth edge (-45 of its centre)
    col = np.clip(np.floor((90.0 - rel) / 90.0 * size), 0, size - 1)
    row = np.floor((45.0 - el) / 90.0 * size)
    ok &= (row >= 0) & (row < size)
    face = np.where(ok, tile, -1).astype(np.int8)
    pixel = np.where(ok, row * size + col, -1).astype(np.int32)
    return face, pixel


class FaceRaster:
    """Incremental nearest-point rasteriser for one view (F faces of S x S pixels).

    Feed the points chunk by chunk in source order with :meth:`add`; each pixel keeps the
    point of smallest range, exact range ties going to the lowest point index (so the
    result does not depend on the chunking). Optional per-point uint8 attributes (colour,
    ground truth) of the winners are carried along.

    Parameters
    ----------
    n_faces, face_size
        Image stack shape (F, S, S).
    n_attributes
        Number of uint8 attributes per point carried to the winners (0 = none).

    Notes
    -----
    Memory: 12 + ``n_attributes`` bytes per pixel (packed range/index key uint64, count
    uint32, attributes), e.g. 4 faces of 512 x 512 with rgb + gt: 17 MB. At most 2**32 - 1
    points (indices are packed into 32 bits).
    """

    def __init__(self, n_faces: int, face_size: int, n_attributes: int = 0) -> None:
        self.n_faces = int(n_faces)
        self.face_size = _check_size(face_size)
        npix = self.face_size * self.face_size
        total = self.n_faces * npix
        self._key = np.full(total, _EMPTY_KEY, dtype=np.uint64)
        self._count = np.zeros(total, dtype=np.uint32)
        self._attr = np.zeros((total, int(n_attributes)), dtype=np.uint8)

    def add(
        self,
        face: np.ndarray,
        pixel: np.ndarray,
        rng: np.ndarray,
        *,
        start: int = 0,
        attributes: np.ndarray | None = None,
    ) -> None:
        """Add a chunk of points whose first point has index ``start``.

        ``face`` int8 (n,), ``pixel`` int32 (n,), ``rng`` float32 (n,) as returned by
        :func:`project_to_faces`; ``attributes`` uint8 (n, n_attributes) when the raster
        carries attributes. Points with face -1 or a negative / non-finite range are
        ignored. Chunks may come in any order (the result does not depend on it).
        """
        face = np.ascontiguousarray(face, dtype=np.int8)
        pixel = np.ascontiguousarray(pixel, dtype=np.int32)
        rng = np.ascontiguousarray(rng, dtype=np.float32)
        n = face.shape[0]
        if not (face.shape == pixel.shape == rng.shape) or face.ndim != 1:
            raise ValueError(
                f"face, pixel and rng must be 1-D of one length; got {face.shape}, "
                f"{pixel.shape}, {rng.shape}"
            )
        if start < 0 or start + n > _MAX_POINTS:
            raise ValueError(
                f"point indices {start}..{start + n} outside [0, {_MAX_POINTS}); scans of more "
                "than 4.29 billion points are not supported"
            )
        nattr = self._attr.shape[1]
        if nattr == 0:
            if attributes is not None:
                raise ValueError("this FaceRaster was made with n_attributes=0")
            attributes = np.empty((n, 0), dtype=np.uint8)
        else:
            if attributes is None:
                raise ValueError(f"attributes (n, {nattr}) uint8 are required")
            attributes = np.ascontiguousarray(attributes, dtype=np.uint8)
            if attributes.shape != (n, nattr):
                raise ValueError(f"attributes must have shape {(n, nattr)}, got {attributes.shape}")
        if n and int(face.max()) >= self.n_faces:
            raise ValueError(
                f"face index {int(face.max())} >= n_faces {self.n_faces}; project with the "
                "same faces as the raster"
            )
        npix = self.face_size * self.face_size
        bad = kernels.raster(
            face, pixel, rng.view(np.uint32), int(start), self.n_faces, self.face_size,
            self._key, self._count, attributes, self._attr,
        )  # fmt: skip
        if bad:
            raise ValueError(
                f"{bad} points have a pixel outside [0, {npix}); project with the same "
                f"face_size ({self.face_size}) as the raster"
            )

    def _shape(self, a: np.ndarray) -> np.ndarray:
        # internal storage is (F, col, row, ...): return a row-major (F, S, S, ...) copy
        s = self.face_size
        a = a.reshape((self.n_faces, s, s) + a.shape[1:])
        return np.ascontiguousarray(a.swapaxes(1, 2))

    def images(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return ``(point_index, depth, count)`` as row-major (F, S, S) arrays.

        ``point_index`` int64 (-1 where empty), ``depth`` float32 range of the winner
        (NaN where empty), ``count`` uint32. Fresh arrays: adding more chunks later does
        not change them.
        """
        F, S = self.n_faces, self.face_size
        idx = np.empty((F, S, S), dtype=np.int64)
        depth = np.empty((F, S, S), dtype=np.float32)
        count = np.empty((F, S, S), dtype=np.uint32)
        if sys.byteorder != "little":  # pragma: no cover - no big-endian CI
            key = self._key.reshape(F, S, S).swapaxes(1, 2)
            empty = key == _EMPTY_KEY
            idx[:] = np.where(empty, -1, (key & np.uint64(0xFFFFFFFF)).astype(np.int64))
            depth[:] = (key >> np.uint64(32)).astype(np.uint32).view(np.float32)
            depth[empty] = np.nan
            count[:] = self._count.reshape(F, S, S).swapaxes(1, 2)
        else:
            kernels.finish(self._key, self._count, F, S, idx, depth, count)
        return idx, depth, count

    @property
    def point_index(self) -> np.ndarray:
        """int64 (F, S, S): index of the winning point, -1 where empty."""
        return self.images()[0]

    @property
    def count(self) -> np.ndarray:
        """uint32 (F, S, S): number of points that fell in the pixel."""
        return self.images()[2]

    @property
    def depth(self) -> np.ndarray:
        """float32 (F, S, S): range of the winning point, NaN where empty."""
        return self.images()[1]

    @property
    def attributes(self) -> np.ndarray:
        """uint8 (F, S, S, n_attributes) of the winners (0 where empty)."""
        return self._shape(self._attr)


def rasterize_nearest(
    face: np.ndarray,
    pixel: np.ndarray,
    rng: np.ndarray,
    *,
    n_faces: int,
    face_size: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Keep the nearest point of every face pixel (paper section 2.1.3).

    Parameters
    ----------
    face, pixel
        Output of :func:`project_to_faces` (int8 / int32, shape (N,)).
    rng
        Range of each point (m), float32 (N,).
    n_faces, face_size
        Image stack shape (F, S, S).

    Returns
    -------
    point_index : numpy.ndarray
        int64 (F, S, S): index of the point with the smallest range in the pixel, exact
        ties going to the lowest index; -1 where no point fell.
    count : numpy.ndarray
        uint32 (F, S, S): number of points in the pixel.

    Notes
    -----
    Memory: 12 bytes per pixel. For chunked input use :class:`FaceRaster` (this function
    is ``FaceRaster.add`` on one chunk); the result is the same for any chunking.
    """
    raster = FaceRaster(n_faces, face_size)
    raster.add(face, pixel, rng, start=0)
    idx, _, count = raster.images()
    return idx, count


# --------------------------------------------------------------------------------------
# Parquet -> Zarr stage
# --------------------------------------------------------------------------------------


def _metadata(pf: Any) -> dict[str, str]:
    raw = pf.schema_arrow.metadata or {}
    out = {}
    for k, v in raw.items():
        key = k.decode("utf-8", "replace")
        if key.startswith("cubeseg."):
            out[key] = v.decode("utf-8", "replace")
    return out


def _batches(pf: Any, columns: list[str], chunk_size: int) -> Iterator[Any]:
    """Yield record batches / tables of about ``chunk_size`` rows, whole row groups if possible.

    Consecutive small row groups are read together (``read_row_groups`` is faster than
    ``iter_batches``); a row group larger than ``2 * chunk_size`` is sliced with
    ``iter_batches`` so that memory stays bounded whatever the writer's row groups.
    """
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


def _result(future: Any, path: Path) -> Any:
    """The next batch from the reader thread; read errors become :class:`FormatError`."""
    import pyarrow as pa

    try:
        return future.result()
    except (OSError, pa.ArrowException) as exc:
        raise FormatError(
            f"{path}: reading failed ({exc}); the file is corrupt or truncated - delete it "
            "and rerun the 'spherical' rule"
        ) from exc


def _open_store(path: Path, n_views: int, n: int, point_chunk: int) -> tuple[Any, Any, Any, Any]:
    """Create the faces store with its per-point arrays: ``(root, face, pixel, codec)``.

    Runs as the first job of ``write_faces``' writer thread, so that importing zarr (about
    0.3 s) overlaps with the first batches' kernels, which leave the GIL free.
    """
    import zarr
    from zarr.codecs import BloscCodec

    comp = BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")
    root = zarr.open_group(str(path), mode="w", zarr_format=3)
    arrays = [
        root.create_array(
            name,
            shape=(n_views, n),
            chunks=(1, point_chunk),
            dtype=dtype,
            fill_value=-1,
            compressors=comp,
            dimension_names=("view", "point"),
        )
        for name, dtype in (("face", "int8"), ("pixel", "int32"))
    ]
    return root, arrays[0], arrays[1], comp


def _store(store: Any, sl: tuple[int, slice], fc: Any, px: Any) -> None:
    _, face_arr, pixel_arr, _ = store.result()  # the writer's first job: done by now
    face_arr[sl] = fc
    pixel_arr[sl] = px


_COLUMN_TYPES = {
    "x": ("float64", "float32"),
    "y": ("float64", "float32"),
    "z": ("float64", "float32"),
    "range": ("float32", "float64"),
    "valid": ("bool",),
    "red": ("uint8",),
    "green": ("uint8",),
    "blue": ("uint8",),
    "gt_label": ("uint8",),
}


def _check_types(schema: Any, path: Path) -> None:
    for name, allowed in _COLUMN_TYPES.items():
        if name in schema.names:
            found = str(schema.field(name).type)
            found = {"double": "float64", "float": "float32"}.get(found, found)
            if found not in allowed:
                raise FormatError(
                    f"{path}: column {name!r} has type {found}; expected {' or '.join(allowed)} "
                    "(spherical Parquet contract) - rerun the 'spherical' rule"
                )


def _arrow_dtype(t: Any) -> np.dtype:
    return np.dtype({"double": "float64", "float": "float32"}.get(str(t), str(t)))


def _to_numpy(arr: Any, name: str, path: Path) -> np.ndarray:
    """Arrow (chunked) array -> numpy without pandas (``to_numpy`` imports pandas: ~1 s)."""
    if hasattr(arr, "chunks"):  # ChunkedArray (from read_row_groups)
        parts = [_to_numpy(c, name, path) for c in arr.chunks]
        if len(parts) == 1:
            return parts[0]
        return np.concatenate(parts) if parts else np.empty(0, dtype=_arrow_dtype(arr.type))
    if arr.null_count:
        raise FormatError(
            f"{path}: column {name!r} has {arr.null_count} nulls; expected none (invalid points "
            "carry valid=False, NaN coordinates) - rerun the 'spherical' rule"
        )
    n, off = len(arr), arr.offset
    buf = arr.buffers()[1]
    if str(arr.type) == "bool":
        bits = np.frombuffer(buf, dtype=np.uint8, count=(off + n + 7) // 8)
        return np.unpackbits(bits, bitorder="little")[off : off + n].view(np.bool_)
    dtype = _arrow_dtype(arr.type)
    return np.frombuffer(buf, dtype=dtype, count=n, offset=off * dtype.itemsize)


def _preview_images(
    rgb: np.ndarray,
    gt: np.ndarray | None,
    faces: tuple[str, ...],
    view: int,
    out: Path,
    pool: Any,
) -> tuple[list[Any], list[Any]]:
    """Queue the PNGs of one view on ``pool`` (zlib releases the GIL); return the tiles."""
    from PIL import Image

    tiles = []
    jobs = []
    for f, name in enumerate(faces):
        img = Image.fromarray(rgb[f])
        jobs.append(pool.submit(img.save, out / f"v{view}_{name}.png", compress_level=1))
        tiles.append(img)
        if gt is not None:
            over = (rgb[f] * 0.6).astype(np.uint8)
            over[gt[f] == 1] = (255, 40, 40)
            jobs.append(
                pool.submit(
                    Image.fromarray(over).save, out / f"v{view}_{name}_gt.png", compress_level=1
                )
            )
    return tiles, jobs


def _overview(rows: list[list[Any]], faces: tuple[str, ...], yaws: list[float], path: Path) -> None:
    from PIL import Image, ImageDraw

    size = rows[0][0].size[0]
    tile = min(size, 256)
    pad = 4
    label_h = 14
    w = len(faces) * (tile + pad) + pad
    h = len(rows) * (tile + label_h + pad) + pad
    sheet = Image.new("RGB", (w, h), (40, 40, 40))
    draw = ImageDraw.Draw(sheet)
    for v, row in enumerate(rows):
        y0 = pad + v * (tile + label_h + pad)
        for f, img in enumerate(row):
            x0 = pad + f * (tile + pad)
            draw.text((x0 + 2, y0), f"view {v} (yaw {yaws[v]:g}) {faces[f]}", fill=(230, 230, 230))
            small = img if tile == size else img.resize((tile, tile), Image.Resampling.BOX)
            sheet.paste(small, (x0, y0 + label_h))
    sheet.save(path, compress_level=1)


def open_face_images(faces_zarr: str | os.PathLike[str]) -> tuple[Any, Any, Any]:
    """Open a faces store for reading its images: ``(group, rgb, point_index)``.

    ``rgb`` (V, F, S, S, 3) and ``point_index`` (V, F, S, S) are returned as lazy Zarr
    arrays (read a face at a time). Raises :class:`~cubeseg.errors.FormatError` naming the
    store when it cannot be opened, lacks one of the two arrays, or their shapes disagree.
    """
    import zarr

    where = f"faces store {str(faces_zarr)!r}"
    hint = "expected a faces Zarr v3 store written by the cubemap rule; rerun it"
    try:
        group = zarr.open_group(str(faces_zarr), mode="r")
    except (FileNotFoundError, ValueError, zarr.errors.GroupNotFoundError) as exc:
        raise FormatError(
            f"{where}: cannot open arrays 'rgb' and 'point_index' ({exc}); {hint}."
        ) from exc
    for name in ("rgb", "point_index"):
        if name not in group:
            raise FormatError(
                f"{where}: cannot open arrays 'rgb' and 'point_index' ('{name}' is missing); {hint}."
            )
    rgb, point_index = group["rgb"], group["point_index"]
    if rgb.ndim != 5 or rgb.shape[-1] != 3 or rgb.shape[2] != rgb.shape[3]:
        raise FormatError(
            f"{where}: 'rgb' has shape {rgb.shape}; expected (V, F, S, S, 3); {hint}."
        )
    if tuple(point_index.shape) != tuple(rgb.shape[:4]):
        raise FormatError(
            f"{where}: 'point_index' has shape {point_index.shape}; expected "
            f"{tuple(rgb.shape[:4])} like 'rgb'; {hint}."
        )
    return group, rgb, point_index


def create_prob_store(
    out_path: str | os.PathLike[str],
    faces: Any,
    faces_zarr: str | os.PathLike[str],
    **attrs: Any,
) -> Any:
    """Create a predictions store at ``out_path`` and return its empty ``prob`` array.

    ``prob`` has the faces store's (V, F, S, S) shape, one chunk per face image, float32 and
    NaN until written. The store's attributes repeat the faces store's geometry (``faces``,
    ``yaw_offsets_deg``, ``face_size``, ``scan``, ``source_sha256``), so that reprojection
    can check the two belong together, plus the given ``attrs`` (the model's description).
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
    return prob


def write_faces(
    spherical_path: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    *,
    preview_dir: str | os.PathLike[str] | None = None,
    face_size: int = 512,
    faces: Sequence[str] = DEFAULT_FACES,
    yaw_offsets_deg: Sequence[float] = (0,),
    chunk_size: int = _POINT_CHUNK,
    projection: str = "cube",
) -> dict[str, Any]:
    """Project a spherical Parquet scan onto cube faces and write the Faces Zarr v3 store.

    Parameters
    ----------
    spherical_path
        Spherical Parquet (columns ``x, y, z, range, valid, red, green, blue`` and
        optionally ``gt_label``; see the BRIEF's contract).
    out_path
        Zarr v3 store to write (``results/faces/{scan}.zarr``), written atomically.
    preview_dir
        Folder for PNG previews (``v{view}_{face}.png``, ``v{view}_{face}_gt.png`` with
        ground truth, ``overview.png``), written atomically; None writes none.
    face_size
        Face image side S (pixels), >= 8.
    faces
        Faces to write, among px, nx, py, ny, pz, nz.
    yaw_offsets_deg
        One cube per yaw offset (views); points are rotated by ``-offset`` about z.
    chunk_size
        Points read per Parquet batch and the Zarr chunk length of the per-point arrays.
    projection
        ``"cube"`` (the method) or ``"panorama"``: equirectangular tiles instead of cube
        faces (:func:`project_to_panorama`; ``faces`` is then ignored and the store's
        faces are :data:`PANORAMA_TILES`, attribute ``projection``), for the ablation of
        the paper's argument against panoramas.

    Returns
    -------
    dict
        Summary: ``scan``, ``n_points``, ``n_valid``, ``faces``, ``yaw_offsets_deg``,
        ``face_size``, ``points_on_faces`` (per view), ``filled_fraction`` (per view and
        face), ``has_gt``.

    Raises
    ------
    FormatError
        The Parquet lacks a required column.
    EmptyScanError
        The scan has no valid point.
    ConfigError
        Bad ``faces``, ``face_size`` or ``yaw_offsets_deg``.

    Notes
    -----
    Memory: the Parquet is streamed in batches of ``chunk_size`` points (about 45 bytes
    per point, 45 MB at 1 M; two batches are alive: the one being projected and the one
    read ahead), and up to ``max(2 * views, 8)`` batches of per-point results (5 bytes per
    point) wait for the writer thread; per view the rasteriser holds 15-16 bytes per
    pixel (16 MB for 4 faces of 512 x 512). Nothing scales with the number of points: a
    20 M point scan peaks at 0.2-0.3 GB of anonymous memory, plus the pages of the
    memory-mapped Parquet it touches (benchmarks/bench_projection.py).
    """
    t_start = time.perf_counter()
    import pyarrow.parquet as pq

    from cubeseg import __version__

    if projection not in ("cube", "panorama"):
        raise ConfigError(f"projection {projection!r}: expected 'cube' or 'panorama'")
    faces = PANORAMA_TILES if projection == "panorama" else _check_faces(faces)
    size = _check_size(face_size)
    yaws = [float(a) for a in np.atleast_1d(np.asarray(yaw_offsets_deg, dtype=np.float64))]
    if not yaws or not all(math.isfinite(a) for a in yaws):
        raise ConfigError(
            f"projection.yaw_offsets_deg is {list(yaw_offsets_deg)}; expected a non-empty list "
            "of finite angles in degrees, e.g. [0, 45]"
        )
    if int(chunk_size) < 1:
        raise ConfigError(f"chunk_size is {chunk_size}; expected a positive integer")
    chunk_size = int(chunk_size)
    spherical_path = Path(spherical_path)
    try:
        pf = pq.ParquetFile(spherical_path, memory_map=True)  # measured: a third of the CPU
    except Exception as exc:  # pyarrow raises ArrowInvalid / OSError
        raise FormatError(
            f"{spherical_path}: cannot be read as Parquet ({exc}); expected the spherical "
            "Parquet of the 'spherical' rule - delete it and rerun that rule"
        ) from exc
    names = set(pf.schema_arrow.names)
    missing = [c for c in _REQUIRED_COLUMNS if c not in names]
    if missing:
        raise FormatError(
            f"{spherical_path}: missing column(s) {missing}; found {sorted(names)}; expected "
            f"the spherical Parquet contract ({', '.join(_REQUIRED_COLUMNS)}, ...) - rerun the "
            "'spherical' rule"
        )
    _check_types(pf.schema_arrow, spherical_path)
    has_gt = "gt_label" in names
    meta = _metadata(pf)
    scan = meta.get("cubeseg.scan", spherical_path.stem)
    sha = meta.get("cubeseg.source_sha256", "")
    n = int(pf.metadata.num_rows)
    if n == 0:
        raise EmptyScanError(f"{spherical_path}: the scan has no points; expected at least one")
    V, F, S = len(yaws), len(faces), size
    columns = list(_REQUIRED_COLUMNS) + (["gt_label"] if has_gt else [])
    n_attr = 4 if has_gt else 3
    rasters = [FaceRaster(F, S, n_attr) for _ in range(V)]
    on_faces = [0] * V
    n_valid = 0
    point_chunk = min(chunk_size, n)
    logger.info("cubemap %s: %d points, faces %s, S=%d, views %s", scan, n, faces, S, yaws)

    with contextlib.ExitStack() as stack:
        tmp = stack.enter_context(atomic_output(out_path, directory=True))
        tmp_prev = None
        if preview_dir is not None:
            tmp_prev = stack.enter_context(atomic_output(preview_dir, directory=True))
        # Pipeline on 2 threads besides the main one: the reader prefetches the next batch
        # and the writer compresses/stores the per-point arrays of the previous one while
        # the (GIL-free) compiled kernels project and rasterise the current batch. The
        # writer's first job creates the store.
        reader_pool = stack.enter_context(ThreadPoolExecutor(1, thread_name_prefix="read"))
        writer_pool = stack.enter_context(ThreadPoolExecutor(1, thread_name_prefix="write"))
        store = writer_pool.submit(_open_store, tmp, V, n, point_chunk)
        # PNG previews at the end: two threads (zlib releases the GIL), which import PIL
        # now, while the compiled kernels below leave the GIL free (measured 0.05 s).
        pool = stack.enter_context(ThreadPoolExecutor(2, thread_name_prefix="preview"))
        pil = pool.submit(importlib.import_module, "PIL.ImageDraw") if tmp_prev else None
        batches = _batches(pf, columns, chunk_size)
        ahead = reader_pool.submit(next, batches, None)
        writes: collections.deque[Any] = collections.deque()
        start = 0
        clock = {"wait_read": 0.0, "project": 0.0, "raster": 0.0, "wait_write": 0.0}
        t0 = time.perf_counter()
        while True:
            t = time.perf_counter()
            batch = _result(ahead, spherical_path)
            clock["wait_read"] += time.perf_counter() - t
            if batch is None:
                break
            ahead = reader_pool.submit(next, batches, None)
            m = batch.num_rows
            cols = {c: _to_numpy(batch.column(c), c, spherical_path) for c in columns}
            valid = cols["valid"]
            n_valid += int(np.count_nonzero(valid))
            attr = np.empty((m, n_attr), dtype=np.uint8)
            attr[:, 0] = cols["red"]
            attr[:, 1] = cols["green"]
            attr[:, 2] = cols["blue"]
            if has_gt:
                attr[:, 3] = cols["gt_label"]
            rng = np.asarray(cols["range"], dtype=np.float32)
            for v, yaw in enumerate(yaws):
                t = time.perf_counter()
                if projection == "panorama":
                    fc, px = project_to_panorama(
                        cols["x"], cols["y"], cols["z"], valid, face_size=S, yaw_deg=yaw
                    )
                else:
                    fc, px = project_to_faces(
                        cols["x"], cols["y"], cols["z"], valid, faces=faces, face_size=S,
                        yaw_deg=yaw,
                    )  # fmt: skip
                t1 = time.perf_counter()
                rasters[v].add(fc, px, rng, start=start, attributes=attr)
                on_faces[v] += int(np.count_nonzero(fc >= 0))
                t2 = time.perf_counter()
                sl = (v, slice(start, start + m))
                writes.append(writer_pool.submit(_store, store, sl, fc, px))
                while len(writes) > max(2 * V, 8):  # bound the memory of queued writes (5 B/point)
                    writes.popleft().result()
                clock["project"] += t1 - t
                clock["raster"] += t2 - t1
                clock["wait_write"] += time.perf_counter() - t2
            del cols, attr, rng, valid, batch
            start += m
        t = time.perf_counter()
        for w in writes:
            w.result()
        root, _, _, comp = store.result()  # raises what creating the store raised
        clock["wait_write"] += time.perf_counter() - t
        clock["points_total"] = time.perf_counter() - t0
        clock["set_up"] = t0 - t_start
        logger.info(
            "cubemap %s: per-point pass %s", scan, {k: round(v, 3) for k, v in clock.items()}
        )
        if start != n:
            raise FormatError(
                f"{spherical_path}: read {start} rows but the footer says {n}; the file is "
                "truncated - rerun the 'spherical' rule"
            )
        if n_valid == 0:
            raise EmptyScanError(
                f"{spherical_path}: none of the {n} points is valid (finite, range >= "
                "min_range); expected at least one - check the scan and projection.min_range"
            )

        img_chunks = (1, 1, S, S)
        rgb_arr = root.create_array(
            "rgb", shape=(V, F, S, S, 3), chunks=img_chunks + (3,), dtype="uint8", fill_value=0,
            compressors=comp, dimension_names=("view", "face", "row", "col", "channel"),
        )  # fmt: skip
        dims = ("view", "face", "row", "col")
        depth_arr = root.create_array(
            "depth", shape=(V, F, S, S), chunks=img_chunks, dtype="float32",
            fill_value=float("nan"), compressors=comp, dimension_names=dims,
        )  # fmt: skip
        idx_arr = root.create_array(
            "point_index", shape=(V, F, S, S), chunks=img_chunks, dtype="int64", fill_value=-1,
            compressors=comp, dimension_names=dims,
        )  # fmt: skip
        count_arr = root.create_array(
            "count", shape=(V, F, S, S), chunks=img_chunks, dtype="uint32", fill_value=0,
            compressors=comp, dimension_names=dims,
        )  # fmt: skip
        gt_arr = None
        if has_gt:
            gt_arr = root.create_array(
                "gt_mask", shape=(V, F, S, S), chunks=img_chunks, dtype="uint8", fill_value=0,
                compressors=comp, dimension_names=dims,
            )  # fmt: skip

        filled: list[list[float]] = []
        previews: list[list[Any]] = []
        pending: list[Any] = []
        if pil is not None:
            pil.result()
        for v, raster in enumerate(rasters):
            attrs = raster.attributes
            idx, depth, count = raster.images()
            empty = idx < 0
            rgb = np.ascontiguousarray(attrs[..., :3])
            rgb[empty] = 0
            gt = None
            if gt_arr is not None:
                gt = (attrs[..., 3] == 1).astype(np.uint8)
                gt[empty] = 0
            if tmp_prev is not None:  # first, so that the PNGs encode while Zarr writes
                tiles, jobs = _preview_images(rgb, gt, faces, v, tmp_prev, pool)
                previews.append(tiles)
                pending.extend(jobs)
            rgb_arr[v] = rgb
            depth_arr[v] = depth
            idx_arr[v] = idx
            count_arr[v] = count
            if gt_arr is not None:
                gt_arr[v] = gt
            filled.append([float(1.0 - e.mean()) for e in empty])
        if tmp_prev is not None:
            pending.append(pool.submit(_overview, previews, faces, yaws, tmp_prev / "overview.png"))
            for job in pending:
                job.result()  # re-raises a failed PNG write
        t_images = time.perf_counter()
        root.attrs.update(
            {
                "faces": list(faces),
                "yaw_offsets_deg": yaws,
                "face_size": S,
                "scan": scan,
                "source_sha256": sha,
                "cubeseg_version": __version__,
                "n_points": n,
                "n_valid": n_valid,
                "projection": projection,
            }
        )
        if projection == "cube":
            root.attrs["face_bases"] = {k: [list(b) for b in FACE_BASES[k]] for k in faces}

    summary = {
        "scan": scan,
        "n_points": n,
        "n_valid": n_valid,
        "faces": list(faces),
        "yaw_offsets_deg": yaws,
        "face_size": S,
        "points_on_faces": on_faces,
        "filled_fraction": filled,
        "has_gt": has_gt,
    }
    logger.info(
        "cubemap %s: images and previews %.3f s, store finished %.3f s",
        scan, t_images - t0 - clock["points_total"], time.perf_counter() - t_images,
    )  # fmt: skip
    logger.info("cubemap %s done: %s", scan, json.dumps(summary))
    return summary
