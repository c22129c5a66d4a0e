"""The cube map's array API (:mod:`cubeseg.projection.cubemap`, which re-exports these names):
points to cube faces or panorama tiles, and the nearest point of every pixel."""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence

import numpy as np

from cubeseg import kernels
from cubeseg.errors import ConfigError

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

_EMPTY_KEY = np.uint64(0xFFFFFFFFFFFFFFFF)
_MAX_POINTS = 0xFFFFFFFF  # point indices are packed into 32 bits of the pixel key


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
