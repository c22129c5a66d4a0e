"""Streaming readers for real scanner files: LAS/LAZ, E57 and Leica PTX.

:func:`open_scan` inspects a scan file (header only) and returns a
:class:`ScanSource`, whose :meth:`ScanSource.chunks` yields the points in
source order as dictionaries of numpy arrays, ``chunk_size`` points at a
time, so that a 20-million-point scan never has to be held in memory at once.

Every chunk holds the same keys (see :attr:`ScanSource.fields`):

``x, y, z``
    float64 coordinates in metres (file coordinates, or scanner coordinates
    with ``frame="scanner"``).
``red, green, blue``
    uint8 colour after conversion to 8 bits (or grey values made from the
    intensity with ``color="intensity"``).
``intensity``
    float32, as stored in the file, when the file has an intensity field.
``valid``
    bool, False for points without a return (PTX ``0 0 0`` points, E57
    points with a non-zero ``cartesianInvalidState``/``sphericalInvalidState``).
``gt_label`` (uint8), ``tree_id`` (int32)
    ground truth, when the file has these extra dimensions (synthetic LAZ).
``row_index``, ``column_index`` (int32)
    the scanner's structured grid, for E57 files that store it and for PTX.

Colour rules are described in docs/spherical.md.
"""

from __future__ import annotations

import contextlib
import functools
import io
import logging
import math
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import laspy
import numpy as np

from cubeseg import kernels
from cubeseg.errors import ConfigError, EmptyScanError, MissingColorError, ScanReadError
from cubeseg.io import lazworker

__all__ = [
    "SUPPORTED_EXTENSIONS",
    "COLOR_MODES",
    "ScanSource",
    "open_scan",
    "count_scans",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
]

log = logging.getLogger(__name__)

#: File extensions (lower case) understood by :func:`open_scan` and the format name of each.
SUPPORTED_EXTENSIONS: dict[str, str] = {".las": "las", ".laz": "las", ".e57": "e57", ".ptx": "ptx"}
#: Valid values of the ``color`` option.
COLOR_MODES: tuple[str, ...] = ("rgb", "intensity")

#: Most intensity values kept to estimate the 0.5/99.5 percentiles of float intensities.
_PERCENTILE_SAMPLE = 2_000_000
_LOW_PCT, _HIGH_PCT = 0.5, 99.5

Chunk = dict[str, np.ndarray]


class _ColorRuleChanged(Exception):
    """Internal: a LAS file assumed to hold 8-bit colour turned out to hold 16-bit colour."""


# --------------------------------------------------------------------------------------------
# small geometry helpers
# --------------------------------------------------------------------------------------------


def quaternion_to_matrix(q: np.ndarray | list[float]) -> np.ndarray:
    """Return the 3x3 rotation matrix of a quaternion ``[w, x, y, z]`` (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(r: np.ndarray) -> list[float]:
    """Return the quaternion ``[w, x, y, z]`` (w >= 0) of a 3x3 rotation matrix."""
    m = np.asarray(r, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    qa = np.asarray(q)
    qa /= np.linalg.norm(qa)
    if qa[0] < 0:
        qa = -qa
    return [float(v) for v in qa]


def _apply_pose(chunk: Chunk, rotation: np.ndarray, translation: np.ndarray) -> None:
    """In place: p <- R p + t for the x, y, z arrays of a chunk."""
    x, y, z = chunk["x"], chunk["y"], chunk["z"]
    r = rotation
    nx = r[0, 0] * x + r[0, 1] * y + r[0, 2] * z + translation[0]
    ny = r[1, 0] * x + r[1, 1] * y + r[1, 2] * z + translation[1]
    nz = r[2, 0] * x + r[2, 1] * y + r[2, 2] * z + translation[2]
    chunk["x"], chunk["y"], chunk["z"] = nx, ny, nz


def _scale_to_u8(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Linearly map ``[lo, hi]`` to ``0..255`` (rounded, clipped) as uint8."""
    span = hi - lo
    if not np.isfinite(span) or span <= 0:
        return np.zeros(values.shape, dtype=np.uint8)
    out = (np.asarray(values, dtype=np.float32) - np.float32(lo)) * np.float32(255.0 / span)
    np.clip(out, 0, 255, out=out)
    np.rint(out, out=out)
    out[np.isnan(out)] = 0
    return out.astype(np.uint8)


def _unpack_las(
    pts: Any, scales: np.ndarray, offsets: np.ndarray, *, rgb: bool, intensity: bool,
    extra: tuple[str, ...],
) -> tuple[dict[str, np.ndarray], int]:  # fmt: skip
    """Copy what the spherical stage needs out of a chunk of LAS point records, in one pass.

    Reading each field of a packed record array on its own streams the whole array through
    the cache once per field (nine times for x, y, z, colour, intensity and ground truth);
    this reads every record once. Returns the arrays (x, y, z float64 scaled as laspy does;
    ``rgb_bytes`` uint8 (2, 3, n): the high and the low bytes of the 16-bit red, green and
    blue, so that either 8-bit rule is a view; ``intensity`` float32; the ``extra``
    dimensions as uint8 / int32 for gt_label / tree_id) and the largest colour value.
    """
    a = pts.array
    n = len(a)
    empty = np.empty(0, dtype=np.uint16)
    out = {k: np.empty(n, dtype=np.float64) for k in ("x", "y", "z")}
    rgb_bytes = np.empty((2, 3, n) if rgb else (2, 3, 0), dtype=np.uint8)
    inten = np.empty(n if intensity else 0, dtype=np.float32)
    kinds = {"gt_label": np.uint8, "tree_id": np.int32}
    ext = [np.empty(n, dtype=kinds[k]) for k in extra] + [np.empty(0, np.uint8)] * 2
    src = [a[k] for k in extra] + [np.empty(0, np.uint8)] * 2
    peak = kernels.unpack(
        a["X"], a["Y"], a["Z"], np.asarray(scales, np.float64), np.asarray(offsets, np.float64),
        a["red"] if rgb else empty, a["green"] if rgb else empty, a["blue"] if rgb else empty,
        a["intensity"] if intensity else empty, src[0], src[1],
        out["x"], out["y"], out["z"], rgb_bytes, inten, ext[0], ext[1],
    )  # fmt: skip
    if rgb:
        out["rgb_bytes"] = rgb_bytes
    if intensity:
        out["intensity"] = inten
    for k, v in zip(extra, ext, strict=False):
        out[k] = v
    return out, int(peak)


def _grey(chunk: Chunk, lo: float, hi: float) -> None:
    """In place: red = green = blue = intensity scaled from ``[lo, hi]`` to 0..255."""
    g = _scale_to_u8(chunk["intensity"], lo, hi)
    chunk["red"], chunk["green"], chunk["blue"] = g, g.copy(), g.copy()


class _PercentileSampler:
    """Collect a systematic subsample of float intensities, then estimate percentiles."""

    def __init__(self, n_points: int) -> None:
        self.step = max(1, math.ceil(n_points / _PERCENTILE_SAMPLE))
        self.offset = 0
        self.parts: list[np.ndarray] = []

    def add(self, values: np.ndarray, mask: np.ndarray | None = None) -> None:
        n = len(values)
        sel = values[self.offset :: self.step]
        if mask is not None:
            sel = sel[mask[self.offset :: self.step]]
        self.parts.append(np.asarray(sel, dtype=np.float64))
        self.offset = (self.offset - n) % self.step

    def limits(self) -> tuple[float, float]:
        v = np.concatenate(self.parts) if self.parts else np.empty(0)
        v = v[np.isfinite(v)]
        if v.size == 0:
            return 0.0, 0.0
        lo, hi = np.percentile(v, [_LOW_PCT, _HIGH_PCT])
        return float(lo), float(hi)


def _percentiles_from_histogram(hist: np.ndarray) -> tuple[float, float]:
    """0.5/99.5 percentiles (lower values) of integer data given as a bincount."""
    total = hist.sum()
    if total == 0:
        return 0.0, 0.0
    cdf = np.cumsum(hist)
    lo = int(np.searchsorted(cdf, total * _LOW_PCT / 100.0, side="left"))
    hi = int(np.searchsorted(cdf, total * _HIGH_PCT / 100.0, side="left"))
    return float(lo), float(hi)


# --------------------------------------------------------------------------------------------
# the public source object
# --------------------------------------------------------------------------------------------


@dataclass
class ScanSource:
    """One scan of a scan file, opened for streaming.

    Attributes
    ----------
    path
        The scan file.
    format
        ``"las"`` (LAS and LAZ), ``"e57"`` or ``"ptx"``.
    n_points
        Number of points of this scan (every record, valid or not).
    has_ground_truth
        True when the points carry ``gt_label`` (synthetic scans).
    has_color
        True when the file stores colour.
    fields
        Names of the arrays every chunk holds.
    pose
        ``{"rotation": [w, x, y, z], "translation": [x, y, z]}`` mapping the
        scanner's own coordinates to the file coordinates (E57 pose, PTX
        header transform), or None when the file has none (LAS, E57 without
        pose).
    color
        ``"rgb"`` or ``"intensity"`` (how red, green and blue are made).
    scan_index
        Index of the scan within the file (0 for LAS).
    chunk_size
        Points per chunk.
    laz_worker
        LAZ decompression in a worker process: None (automatic: compressed files of more
        than two chunks, on POSIX), True or False.
    threads
        Decompression threads of the LAZ worker (None: every CPU, lazrs' default).
    """

    path: Path
    format: str
    n_points: int
    has_ground_truth: bool
    has_color: bool
    fields: tuple[str, ...]
    pose: dict[str, list[float]] | None
    color: str
    scan_index: int
    chunk_size: int
    laz_worker: bool | None = None
    threads: int | None = None
    _backend: Any = field(repr=False, default=None)

    def chunks(self, *, frame: str = "file") -> Iterator[Chunk]:
        """Yield the points in source order, ``chunk_size`` at a time.

        Parameters
        ----------
        frame
            ``"file"``: coordinates as the file defines them (E57 pose and PTX
            transform applied, as a registration would place them).
            ``"scanner"``: the scanner's own coordinates (the stored local
            coordinates of E57/PTX, i.e. the pose undone; LAS: the file
            coordinates, LAS has no pose).

        Yields
        ------
        dict of str to numpy.ndarray
            One array per name in :attr:`fields`, all of the chunk's length.

        Raises
        ------
        ScanReadError
            When the file turns out to be corrupt or truncated while reading.

        Notes
        -----
        Memory: about 60 bytes per point of one chunk (plus the reader's own
        buffers). LAS colour with an unknown bit depth costs one extra pass
        over the RGB layer before the first chunk (see docs/spherical.md);
        ``color="intensity"`` costs one extra pass over the intensity.
        """
        if frame not in ("file", "scanner"):
            raise ConfigError(f"frame must be one of 'file', 'scanner'; got {frame!r}")
        yield from self._chunks(frame=frame, optimistic=False)

    def _chunks(self, *, frame: str, optimistic: bool) -> Iterator[Chunk]:
        """Internal iterator; ``optimistic`` lets LAS colour depth be guessed (may raise
        :class:`_ColorRuleChanged`, after which a restart reads with the right rule)."""
        try:
            yield from self._backend.iter_chunks(self, frame=frame, optimistic=optimistic)
        except (_ColorRuleChanged, ScanReadError, EmptyScanError, MissingColorError):
            raise
        except Exception as exc:  # noqa: BLE001 - any reader failure is a read error
            raise ScanReadError(
                f"{self.path}: reading the points failed ({type(exc).__name__}: {exc}); the file "
                "is corrupt or truncated. Re-export it from the scanner software."
            ) from exc


# --------------------------------------------------------------------------------------------
# LAS / LAZ
# --------------------------------------------------------------------------------------------


class _LasBackend:
    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            with laspy.open(path, laz_backend=laspy.LazBackend.LazrsParallel) as reader:
                header = reader.header
                self.n_points = int(header.point_count)
                dims = set(header.point_format.dimension_names)
                self.is_compressed = bool(header.are_points_compressed)
                self.point_size = int(header.point_format.size)
                self.offset_to_points = int(header.offset_to_point_data)
                self.point_format_id = int(header.point_format.id)
                self.scales = np.array(header.scales, dtype=np.float64)
                self.offsets = np.array(header.offsets, dtype=np.float64)
                self.header = header  # kept for the chunk readers: no second header read
                extra_dims = {d.name: d for d in header.point_format.extra_dimensions}
        except Exception as exc:  # noqa: BLE001
            raise ScanReadError(
                f"{path}: not a readable LAS/LAZ file ({type(exc).__name__}: {exc}). Check that "
                "the file is complete and really LAS/LAZ."
            ) from exc
        if not self.is_compressed:
            need = self.offset_to_points + self.n_points * self.point_size
            have = path.stat().st_size
            if have < need:
                raise ScanReadError(
                    f"{path}: truncated LAS file: the header announces {self.n_points} points "
                    f"({need} bytes) but the file has {have} bytes. Copy the file again."
                )
        self.has_color = {"red", "green", "blue"} <= dims
        self.has_intensity = "intensity" in dims
        self.has_gt = "gt_label" in dims
        self.has_tree = "tree_id" in dims
        #: the ground-truth extra dimensions present, in field order
        self.gt_fields = tuple(k for k in ("gt_label", "tree_id") if k in dims)
        for name in self.gt_fields:
            d = extra_dims.get(name)
            if d is not None and (
                d.num_elements != 1 or d.scales is not None or d.kind.name == "FloatingPoint"
            ):
                raise ScanReadError(
                    f"{path}: the extra dimension {name!r} is {d.num_elements} x {d.kind.name} "
                    f"({d.num_bits} bits, scales {d.scales}); cubeseg reads {name} as ground truth "
                    "and needs one unscaled integer per point. Rename or drop that dimension."
                )
        self.color_shift: int | None = None  # 0: 8-bit values as they are, 8: >> 8
        self.intensity_limits: tuple[float, float] | None = None

    def fields(self) -> tuple[str, ...]:
        f = ["x", "y", "z", "red", "green", "blue"]
        if self.has_intensity:
            f.append("intensity")
        f.append("valid")
        if self.has_gt:
            f.append("gt_label")
        if self.has_tree:
            f.append("tree_id")
        return tuple(f)

    def _prepass(self, selection_names: list[str], fn: Callable[[Any], None], chunk: int) -> None:
        sel = laspy.DecompressionSelection.base()
        for name in selection_names:
            sel |= getattr(laspy.DecompressionSelection, name)
        with laspy.open(
            self.path, laz_backend=laspy.LazBackend.LazrsParallel, decompression_selection=sel
        ) as reader:
            for pts in reader.chunk_iterator(chunk):
                fn(pts)

    def _ensure_color_shift(self, chunk: int) -> int:
        if self.color_shift is None:
            peak = [0]

            def upd(pts: Any) -> None:
                if len(pts):
                    peak[0] = max(
                        peak[0], int(pts.red.max()), int(pts.green.max()), int(pts.blue.max())
                    )

            self._prepass(["RGB"], upd, chunk)
            self.color_shift = 0 if peak[0] <= 255 else 8
        return self.color_shift

    def _ensure_intensity_limits(self, chunk: int) -> tuple[float, float]:
        if self.intensity_limits is None:
            hist = np.zeros(65536, dtype=np.int64)

            def upd(pts: Any) -> None:
                hist[:] += np.bincount(np.asarray(pts.intensity), minlength=65536)

            self._prepass(["INTENSITY"], upd, chunk)
            self.intensity_limits = _percentiles_from_histogram(hist)
        return self.intensity_limits

    def _selection(self, use_rgb: bool) -> laspy.DecompressionSelection:
        """The LAZ layers :meth:`iter_chunks` uses; the others are not decompressed."""
        DS = laspy.DecompressionSelection
        sel = DS.base() | DS.Z  # base() is x, y and the return numbers only
        if use_rgb:
            sel |= DS.RGB
        if self.has_intensity:
            sel |= DS.INTENSITY
        if self.gt_fields:
            sel |= DS.ALL_EXTRA_BYTES
        return sel

    def _warm_up(self, use_rgb: bool) -> None:
        """Run :func:`_unpack_las` on two records, so that its kernel is ready (numba's loads)."""
        pts = laspy.ScaleAwarePointRecord.zeros(2, header=self.header)
        _unpack_las(
            pts, self.scales, self.offsets, rgb=use_rgb, intensity=self.has_intensity,
            extra=self.gt_fields,
        )  # fmt: skip

    def _records(self, src: ScanSource, use_rgb: bool) -> Iterator[Any]:
        """Point records in file order, ``src.chunk_size`` at a time, each valid until the next.

        Compressed files of more than two chunks are decompressed by a worker process
        (:mod:`cubeseg.io.lazworker`; lazrs holds the GIL, so in this process the caller's
        work could not overlap with it), unless ``src.laz_worker`` says otherwise.
        """
        sel = self._selection(use_rgb)
        use_worker = src.laz_worker
        if use_worker is None:
            use_worker = self.n_points > 2 * src.chunk_size
        worker = None
        if self.is_compressed and use_worker and lazworker.available():
            try:
                worker = lazworker.LazWorker(
                    self.path, chunk_size=src.chunk_size, selection=int(sel),
                    threads=src.threads, header=self.header,
                )  # fmt: skip
            except OSError as exc:  # no process or shared memory to be had: read here
                log.warning(
                    "%s: could not start the LAZ decompression worker (%s); decompressing in "
                    "this process instead (slower: nothing overlaps with it)",
                    self.path,
                    exc,
                )
        if worker is not None:
            try:
                self._warm_up(use_rgb)  # numba fallback: loads its kernel while the worker starts
                yield from worker
            except lazworker.WorkerExited as exc:
                raise ScanReadError(
                    f"{self.path}: {exc}. This is not a problem of the file: the process was "
                    "stopped from outside (out of memory? killed?). Run the step again; "
                    "open_scan(..., laz_worker=False) reads in this process instead."
                ) from exc
            finally:
                worker.close()
            return
        self._warm_up(use_rgb)
        with laspy.open(
            self.path, laz_backend=laspy.LazBackend.LazrsParallel, decompression_selection=sel
        ) as reader:
            yield from reader.chunk_iterator(src.chunk_size)

    def iter_chunks(self, src: ScanSource, *, frame: str, optimistic: bool) -> Iterator[Chunk]:
        n_chunk = src.chunk_size
        use_rgb = src.color == "rgb"
        if use_rgb and not optimistic:
            self._ensure_color_shift(n_chunk)
        limits = None if use_rgb else self._ensure_intensity_limits(n_chunk)
        seen = 0
        assumed_8bit = False
        extra, scales, offsets = self.gt_fields, self.scales, self.offsets
        with contextlib.closing(self._records(src, use_rgb)) as records:
            for pts in records:
                n = len(pts)
                if n == 0:
                    continue
                out, peak = _unpack_las(
                    pts, scales, offsets, rgb=use_rgb, intensity=self.has_intensity, extra=extra
                )
                if use_rgb:
                    shift = self.color_shift
                    if shift is None:  # optimistic guess, decided on the data seen so far
                        if peak > 255:
                            if assumed_8bit:
                                self.color_shift = 8
                                raise _ColorRuleChanged
                            self.color_shift = shift = 8
                        else:
                            assumed_8bit = True
                            shift = 0
                    # 16-bit colour: the high bytes (v >> 8); 8-bit values in the 16-bit
                    # field (all <= 255): the low bytes. Both are views, no pass.
                    planes = out.pop("rgb_bytes")[0 if shift else 1]
                    out["red"], out["green"], out["blue"] = planes[0], planes[1], planes[2]
                else:
                    assert limits is not None
                    _grey(out, *limits)
                out["valid"] = np.ones(n, dtype=bool)
                seen += n
                yield {k: out[k] for k in src.fields}
        if assumed_8bit and self.color_shift is None:
            self.color_shift = 0
        if seen != self.n_points:
            raise ScanReadError(
                f"{self.path}: truncated or corrupt file: read {seen} points but the header "
                f"announces {self.n_points}. Copy or export the file again."
            )


# --------------------------------------------------------------------------------------------
# E57
# --------------------------------------------------------------------------------------------


class _E57Backend:
    _CART = ("cartesianX", "cartesianY", "cartesianZ")
    _SPH = ("sphericalRange", "sphericalAzimuth", "sphericalElevation")

    def __init__(self, path: Path, scan_index: int | None) -> None:
        import pye57
        from pye57 import libe57

        self.path = path
        self.libe57 = libe57
        try:
            self.e57 = pye57.E57(str(path))
            self.n_scans = int(self.e57.scan_count)
        except Exception as exc:  # noqa: BLE001
            raise ScanReadError(
                f"{path}: not a readable E57 file ({type(exc).__name__}: {exc}). Check that the "
                "file is complete (not truncated) and really E57."
            ) from exc
        self.index = _check_scan_index(path, scan_index, self.n_scans)
        try:
            header = self.e57.get_header(self.index)
            self.header = header
            self.point_fields = list(header.point_fields)
            self.n_points = int(header.point_count)
            self.proto = libe57.StructureNode(header.points.prototype())
            self.pose = self._read_pose(header)
        except ScanReadError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise ScanReadError(
                f"{path}: scan {self.index} has an unreadable header ({type(exc).__name__}: {exc})."
            ) from exc
        pf = set(self.point_fields)
        if set(self._CART) <= pf:
            self.coords = "cartesian"
        elif set(self._SPH) <= pf:
            self.coords = "spherical"
        else:
            raise ScanReadError(
                f"{path}: scan {self.index} has neither cartesianX/Y/Z nor sphericalRange/"
                f"Azimuth/Elevation point fields (found {sorted(pf)})."
            )
        self.has_color = {"colorRed", "colorGreen", "colorBlue"} <= pf
        self.has_intensity = "intensity" in pf
        self.has_grid = {"rowIndex", "columnIndex"} <= pf
        self.invalid_field = (
            "cartesianInvalidState"
            if self.coords == "cartesian" and "cartesianInvalidState" in pf
            else "sphericalInvalidState"
            if self.coords == "spherical" and "sphericalInvalidState" in pf
            else None
        )
        self.color_limits = {c: self._limits(c) for c in ("Red", "Green", "Blue")}
        self.intensity_limits: tuple[float, float] | None = None

    @staticmethod
    def _read_pose(header: Any) -> dict[str, list[float]] | None:
        if not header.has_pose():
            return None
        node = header.node["pose"]
        rot = [1.0, 0.0, 0.0, 0.0]
        trans = [0.0, 0.0, 0.0]
        if node.isDefined("rotation"):
            r = node["rotation"]
            rot = [float(r[k].value()) for k in ("w", "x", "y", "z")]
        if node.isDefined("translation"):
            t = node["translation"]
            trans = [float(t[k].value()) for k in ("x", "y", "z")]
        norm = math.sqrt(sum(v * v for v in rot))
        if norm == 0:
            raise ScanReadError(f"header pose rotation is the zero quaternion {rot}")
        return {"rotation": [v / norm for v in rot], "translation": trans}

    def _node_value(self, node: Any) -> float:
        if hasattr(node, "scaledValue"):
            return float(node.scaledValue())
        return float(node.value())

    def _limits(self, colour: str) -> tuple[float, float] | None:
        name = f"color{colour}"
        if name not in self.point_fields:
            return None
        h = self.header.node
        if h.isDefined("colorLimits"):
            cl = h["colorLimits"]
            lo_n, hi_n = f"color{colour}Minimum", f"color{colour}Maximum"
            if cl.isDefined(lo_n) and cl.isDefined(hi_n):
                return self._node_value(cl[lo_n]), self._node_value(cl[hi_n])
        node = self.proto[name]  # fall back to the field's declared range
        if hasattr(node, "scaledMinimum"):
            return float(node.scaledMinimum()), float(node.scaledMaximum())
        if hasattr(node, "minimum"):
            return float(node.minimum()), float(node.maximum())
        return 0.0, 255.0

    def fields(self) -> tuple[str, ...]:
        f = ["x", "y", "z", "red", "green", "blue"]
        if self.has_intensity:
            f.append("intensity")
        f.append("valid")
        if self.has_grid:
            f += ["row_index", "column_index"]
        return tuple(f)

    def _read(self, names: list[tuple[str, Any]], chunk: int) -> Iterator[tuple[int, dict]]:
        lib = self.libe57
        chunk = max(1, min(chunk, self.n_points))  # no buffer larger than the scan
        bufs = lib.VectorSourceDestBuffer()
        arrays = {}
        for name, dtype in names:
            a = np.empty(chunk, dtype=dtype)
            arrays[name] = a
            bufs.append(lib.SourceDestBuffer(self.e57.image_file, name, a, chunk, True, True))
        reader = self.header.points.reader(bufs)
        try:
            while True:
                n = int(reader.read())
                if n == 0:
                    break
                yield n, arrays
        finally:
            reader.close()

    def _ensure_intensity_limits(self, chunk: int) -> tuple[float, float]:
        if self.intensity_limits is None:
            sampler = _PercentileSampler(self.n_points)
            names = [("intensity", np.float32)]
            if self.invalid_field:
                names.append((self.invalid_field, np.int8))
            for n, arrs in self._read(names, chunk):
                mask = arrs[self.invalid_field][:n] == 0 if self.invalid_field else None
                sampler.add(arrs["intensity"][:n], mask)
            self.intensity_limits = sampler.limits()
        return self.intensity_limits

    def iter_chunks(self, src: ScanSource, *, frame: str, optimistic: bool) -> Iterator[Chunk]:
        use_rgb = src.color == "rgb"
        limits = None if use_rgb else self._ensure_intensity_limits(src.chunk_size)
        coord_names = self._CART if self.coords == "cartesian" else self._SPH
        names: list[tuple[str, Any]] = [(c, np.float64) for c in coord_names]
        if self.has_intensity:
            names.append(("intensity", np.float32))
        if use_rgb:
            names += [(f"color{c}", np.float64) for c in ("Red", "Green", "Blue")]
        if self.has_grid:
            names += [("rowIndex", np.longlong), ("columnIndex", np.longlong)]
        if self.invalid_field:
            names.append((self.invalid_field, np.int8))
        rot = trans = None
        if frame == "file" and self.pose is not None:
            rot = quaternion_to_matrix(self.pose["rotation"])
            trans = np.asarray(self.pose["translation"], dtype=np.float64)
        seen = 0
        for n, a in self._read(names, src.chunk_size):
            out: Chunk = {}
            if self.coords == "cartesian":
                out["x"] = a["cartesianX"][:n].copy()
                out["y"] = a["cartesianY"][:n].copy()
                out["z"] = a["cartesianZ"][:n].copy()
            else:
                rng = a["sphericalRange"][:n]
                az = a["sphericalAzimuth"][:n]
                el = a["sphericalElevation"][:n]
                rc = rng * np.cos(el)
                out["x"], out["y"], out["z"] = rc * np.cos(az), rc * np.sin(az), rng * np.sin(el)
            if rot is not None:
                _apply_pose(out, rot, trans)
            if self.has_intensity:
                out["intensity"] = a["intensity"][:n].copy()
            if use_rgb:
                for c, key in (("Red", "red"), ("Green", "green"), ("Blue", "blue")):
                    lo, hi = self.color_limits[c]  # type: ignore[misc]
                    out[key] = _scale_to_u8(a[f"color{c}"][:n], lo, hi)
            else:
                assert limits is not None
                _grey(out, *limits)
            if self.invalid_field:
                out["valid"] = a[self.invalid_field][:n] == 0
            else:
                out["valid"] = np.ones(n, dtype=bool)
            if self.has_grid:
                out["row_index"] = a["rowIndex"][:n].astype(np.int32)
                out["column_index"] = a["columnIndex"][:n].astype(np.int32)
            seen += n
            yield {k: out[k] for k in src.fields}
        if seen != self.n_points:
            raise ScanReadError(
                f"{self.path}: scan {self.index}: read {seen} points but the header announces "
                f"{self.n_points}; the file is truncated or corrupt."
            )


# --------------------------------------------------------------------------------------------
# PTX (Leica ASCII)
# --------------------------------------------------------------------------------------------


@dataclass
class _PtxScan:
    columns: int
    rows: int
    scanner_position: np.ndarray
    scanner_axes: np.ndarray  # 3x3, rows = registered X, Y, Z axes
    matrix: np.ndarray  # 4x4, row-vector convention: [x y z 1] @ M
    data_start: int  # byte offset of the first point line
    data_end: int  # byte offset after the last point line
    n_values: int  # numbers per point line (4 or 7)

    @property
    def n_points(self) -> int:
        return self.columns * self.rows


def _skip_lines(fh: Any, start: int, n_lines: int, path: Path, what: str) -> int:
    """Return the byte offset after ``n_lines`` newlines starting at ``start``."""
    fh.seek(start)
    pos = start
    remaining = n_lines
    if remaining == 0:
        return start
    while True:
        block = fh.read(1 << 24)
        if not block:
            if remaining == 1 and pos > start:
                return pos  # last line without a trailing newline
            raise ScanReadError(
                f"{path}: truncated PTX file: {what} announces {n_lines} point lines but the "
                f"file ends after {n_lines - remaining}. Export the scan again."
            )
        c = block.count(b"\n")
        if c < remaining:
            remaining -= c
            pos += len(block)
            continue
        nl = np.flatnonzero(np.frombuffer(block, dtype=np.uint8) == 10)
        return pos + int(nl[remaining - 1]) + 1


def _ptx_index(path: Path) -> list[_PtxScan]:
    """Read every scan header of a PTX file; the point lines are skipped, not parsed.

    The result is cached per (path, size, modification time): the workflow asks for the
    scan count while building its DAG, and the reader asks again when it opens the scan.
    """
    st = path.stat()
    return list(_ptx_index_cached(str(path.resolve()), st.st_size, st.st_mtime_ns))


@functools.lru_cache(maxsize=64)
def _ptx_index_cached(path_str: str, size: int, mtime_ns: int) -> tuple[_PtxScan, ...]:
    return tuple(_ptx_index_uncached(Path(path_str)))


def _ptx_index_uncached(path: Path) -> list[_PtxScan]:
    scans: list[_PtxScan] = []
    size = path.stat().st_size
    with open(path, "rb") as fh:
        pos = 0
        while pos < size:
            fh.seek(pos)
            head = fh.read(4096)
            if not head.strip():
                break  # trailing blank lines
            lines = head.split(b"\n")
            # skip blank lines between scans
            lead = 0
            while lead < len(lines) and not lines[lead].strip():
                pos += len(lines[lead]) + 1
                lead += 1
            lines = lines[lead:]
            what = f"scan {len(scans)}"
            if len(lines) < 11:
                raise ScanReadError(
                    f"{path}: truncated PTX file: {what} has an incomplete 10-line header."
                )
            try:
                cols = int(lines[0].split()[0])
                rows = int(lines[1].split()[0])
                nums = [[float(v) for v in ln.split()] for ln in lines[2:10]]
            except (ValueError, IndexError) as exc:
                raise ScanReadError(
                    f"{path}: {what} does not start with a PTX header (columns, rows, scanner "
                    f"position, 3 axes, 4x4 matrix): {exc}. Is this really a Leica PTX file?"
                ) from exc
            if cols < 0 or rows < 0 or [len(v) for v in nums] != [3, 3, 3, 3, 4, 4, 4, 4]:
                raise ScanReadError(
                    f"{path}: {what} has a malformed PTX header: expected 2 counts, 4 lines of 3 "
                    "numbers and 4 lines of 4 numbers."
                )
            header_len = sum(len(ln) + 1 for ln in lines[:10])
            data_start = pos + header_len
            first = lines[10].split() if rows * cols > 0 else []
            n_values = len(first)
            if rows * cols > 0 and n_values not in (4, 7):
                raise ScanReadError(
                    f"{path}: {what}: point lines must hold 4 (x y z intensity) or 7 (x y z "
                    f"intensity r g b) numbers, found {n_values}."
                )
            data_end = _skip_lines(fh, data_start, rows * cols, path, what)
            scans.append(
                _PtxScan(
                    columns=cols,
                    rows=rows,
                    scanner_position=np.array(nums[0]),
                    scanner_axes=np.array(nums[1:4]),
                    matrix=np.array(nums[4:8]),
                    data_start=data_start,
                    data_end=data_end,
                    n_values=n_values,
                )
            )
            pos = data_end
    if not scans:
        raise ScanReadError(f"{path}: the PTX file holds no scan header (empty file?).")
    return scans


class _PtxBackend:
    def __init__(self, path: Path, scan_index: int | None) -> None:
        self.path = path
        self.scans = _ptx_index(path)
        self.index = _check_scan_index(path, scan_index, len(self.scans))
        s = self.scans[self.index]
        self.scan = s
        self.n_points = s.n_points
        self.has_color = s.n_values == 7
        self.has_intensity = True
        m = s.matrix
        r_rowvec = m[:3, :3]
        if not np.allclose(m[:3, 3], 0, atol=1e-9) or abs(m[3, 3] - 1) > 1e-9:
            raise ScanReadError(
                f"{path}: scan {self.index}: the PTX transform's last column must be 0 0 0 1, "
                f"found {m[:, 3].tolist()}."
            )
        if not np.allclose(r_rowvec @ r_rowvec.T, np.eye(3), atol=1e-5):
            raise ScanReadError(
                f"{path}: scan {self.index}: the PTX transform is not a rotation plus "
                "translation (its 3x3 part is not orthonormal)."
            )
        # column-vector convention: p_file = R p_local + t, with R = M[:3,:3]^T
        self.rotation = r_rowvec.T.copy()
        self.translation = m[3, :3].copy()
        if not (
            np.allclose(s.scanner_position, self.translation, atol=1e-6)
            and np.allclose(s.scanner_axes, r_rowvec, atol=1e-6)
        ):
            log.warning(
                "%s: scan %d: the scanner position/axes lines differ from the 4x4 transform "
                "(a UCS was applied at export); the 4x4 transform is used",
                path,
                self.index,
            )
        identity = np.allclose(self.rotation, np.eye(3)) and np.allclose(self.translation, 0)
        self.pose = (
            None
            if identity
            else {
                "rotation": matrix_to_quaternion(self.rotation),
                "translation": [float(v) for v in self.translation],
            }
        )
        self.intensity_limits: tuple[float, float] | None = None

    def fields(self) -> tuple[str, ...]:
        return (
            "x",
            "y",
            "z",
            "red",
            "green",
            "blue",
            "intensity",
            "valid",
            "row_index",
            "column_index",
        )

    def _parse(self, chunk: int) -> Iterator[np.ndarray]:
        """Yield (n, n_values) float64 blocks of exactly ``chunk`` point lines (the last one
        shorter), parsed by pandas' C parser."""
        import pandas as pd

        s = self.scan
        n = s.n_points
        if n == 0:
            return
        bytes_per_line = max(1.0, (s.data_end - s.data_start) / n)
        block_bytes = max(1 << 16, int(bytes_per_line * chunk * 1.05))
        done = 0
        with open(self.path, "rb") as fh:
            fh.seek(s.data_start)
            left = s.data_end - s.data_start
            buf = b""
            while done < n:
                want = min(chunk, n - done)
                newlines = np.flatnonzero(np.frombuffer(buf, dtype=np.uint8) == 10)
                while len(newlines) < want and left > 0:
                    more = fh.read(min(block_bytes, left))
                    if not more:
                        break
                    left -= len(more)
                    buf += more
                    newlines = np.flatnonzero(np.frombuffer(buf, dtype=np.uint8) == 10)
                if len(newlines) >= want:
                    cut = int(newlines[want - 1]) + 1
                elif left <= 0 and want == n - done and len(newlines) == want - 1 and buf.strip():
                    cut = len(buf)  # last line without a trailing newline
                else:
                    raise ScanReadError(
                        f"{self.path}: scan {self.index}: truncated point data after point "
                        f"{done + len(newlines)} of {n}."
                    )
                data, buf = buf[:cut], buf[cut:]
                frame = pd.read_csv(
                    io.BytesIO(data),
                    sep=r"\s+",
                    header=None,
                    dtype=np.float64,
                    engine="c",
                    names=list(range(s.n_values)),
                    index_col=False,
                    skip_blank_lines=False,
                )
                arr = frame.to_numpy(dtype=np.float64)
                if arr.shape != (want, s.n_values) or np.isnan(arr).any():
                    raise ScanReadError(
                        f"{self.path}: scan {self.index}: a point line between points {done} and "
                        f"{done + want} does not hold {s.n_values} numbers."
                    )
                done += want
                yield arr

    def _ensure_intensity_limits(self, chunk: int) -> tuple[float, float]:
        if self.intensity_limits is None:
            sampler = _PercentileSampler(self.n_points)
            for arr in self._parse(chunk):
                ret = (arr[:, 0] != 0) | (arr[:, 1] != 0) | (arr[:, 2] != 0)
                sampler.add(arr[:, 3], ret)
            self.intensity_limits = sampler.limits()
        return self.intensity_limits

    def iter_chunks(self, src: ScanSource, *, frame: str, optimistic: bool) -> Iterator[Chunk]:
        use_rgb = src.color == "rgb"
        limits = None if use_rgb else self._ensure_intensity_limits(src.chunk_size)
        rows = self.scan.rows
        start = 0
        for arr in self._parse(src.chunk_size):
            n = len(arr)
            out: Chunk = {
                "x": np.ascontiguousarray(arr[:, 0]),
                "y": np.ascontiguousarray(arr[:, 1]),
                "z": np.ascontiguousarray(arr[:, 2]),
                "intensity": arr[:, 3].astype(np.float32),
            }
            out["valid"] = (out["x"] != 0) | (out["y"] != 0) | (out["z"] != 0)
            if frame == "file" and self.pose is not None:
                _apply_pose(out, self.rotation, self.translation)
            if use_rgb:
                for j, key in ((4, "red"), (5, "green"), (6, "blue")):
                    out[key] = np.clip(np.rint(arr[:, j]), 0, 255).astype(np.uint8)
            else:
                assert limits is not None
                _grey(out, *limits)
            k = np.arange(start, start + n, dtype=np.int64)
            # PTX order: column by column, each column top to bottom
            out["column_index"] = (k // rows).astype(np.int32)
            out["row_index"] = (k % rows).astype(np.int32)
            start += n
            yield {key: out[key] for key in src.fields}


# --------------------------------------------------------------------------------------------
# entry points
# --------------------------------------------------------------------------------------------


def _format_of(path: Path) -> str:
    fmt = SUPPORTED_EXTENSIONS.get(path.suffix.lower())
    if fmt is None:
        raise ScanReadError(
            f"{path}: unknown scan file extension {path.suffix!r}; supported extensions are "
            f"{', '.join(sorted(SUPPORTED_EXTENSIONS))} (LAS/LAZ, E57, Leica PTX). Convert the "
            "scan to one of these formats."
        )
    return fmt


def _check_path(path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    _format_of(p)
    if not p.is_file():
        raise ScanReadError(f"{p}: scan file not found (or not a file). Check the scan's path.")
    return p


def _check_scan_index(path: Path, scan_index: int | None, n_scans: int) -> int:
    if n_scans == 0:
        raise EmptyScanError(f"{path}: the file holds no scan at all.")
    if scan_index is None:
        if n_scans == 1:
            return 0
        raise ScanReadError(
            f"{path}: the file holds {n_scans} scans; set scan_index (0..{n_scans - 1}) in its "
            "config entry, or leave it null in the config to expand every scan as NAME_INDEX."
        )
    if isinstance(scan_index, bool) or not isinstance(scan_index, int | np.integer):
        raise ScanReadError(f"{path}: scan_index must be an integer or null, got {scan_index!r}.")
    if not 0 <= scan_index < n_scans:
        raise ScanReadError(
            f"{path}: scan_index {scan_index} is out of range: the file holds {n_scans} "
            f"scan(s), valid indices are 0..{n_scans - 1}."
        )
    return int(scan_index)


def count_scans(path: str | os.PathLike[str]) -> int:
    """Return the number of scans in a scan file, reading headers only.

    LAS/LAZ: 1. E57: the number of ``data3D`` entries. PTX: the number of
    concatenated scans (each header is read and its point lines are skipped
    by counting newlines, without parsing them).

    Raises
    ------
    ScanReadError
        Unknown extension, missing, corrupt or truncated file.
    """
    p = _check_path(path)
    fmt = _format_of(p)
    if fmt == "las":
        _LasBackend(p)
        return 1
    if fmt == "e57":
        import pye57

        try:
            with pye57.E57(str(p)) as e:
                return int(e.scan_count)
        except Exception as exc:  # noqa: BLE001
            raise ScanReadError(
                f"{p}: not a readable E57 file ({type(exc).__name__}: {exc})."
            ) from exc
    return len(_ptx_index(p))


def open_scan(
    path: str | os.PathLike[str],
    *,
    color: str = "rgb",
    scan_index: int | None = None,
    chunk_size: int = 1_000_000,
    laz_worker: bool | None = None,
    threads: int | None = None,
) -> ScanSource:
    """Open one scan of a LAS/LAZ, E57 or PTX file for streaming.

    Parameters
    ----------
    path
        Scan file; its extension picks the reader (``.las``, ``.laz``, ``.e57``, ``.ptx``).
    color
        ``"rgb"``: the scan's colour (a scan without colour is an error);
        ``"intensity"``: grey values from the intensity, scaled to 0..255 by its
        0.5 and 99.5 percentiles.
    scan_index
        Which scan of a multi-scan E57/PTX file; None is allowed for files with one scan.
    chunk_size
        Points per chunk yielded by :meth:`ScanSource.chunks`.
    laz_worker
        Decompress LAZ in a worker process (:mod:`cubeseg.io.lazworker`) so that the
        caller's work on one chunk overlaps with the decompression of the next. None
        (default): for compressed files of more than two chunks, on POSIX systems.
    threads
        Decompression threads of the LAZ worker; None lets lazrs use every CPU (as it
        always does when decompressing in this process).

    Returns
    -------
    ScanSource

    Raises
    ------
    ScanReadError
        Unknown extension, missing/corrupt/truncated file, scan_index out of range.
    EmptyScanError
        The scan holds no point.
    MissingColorError
        ``color="rgb"`` and the scan has no colour.
    ConfigError
        ``color`` or ``chunk_size`` is not a valid value.

    Notes
    -----
    Only headers are read (PTX: the file is scanned for newlines once to find
    the scan boundaries); memory is constant.
    """
    if color not in COLOR_MODES:
        raise ConfigError(f"color must be one of {', '.join(COLOR_MODES)}; got {color!r}")
    if not isinstance(chunk_size, int | np.integer) or chunk_size < 1:
        raise ConfigError(f"chunk_size must be a positive integer; got {chunk_size!r}")
    if threads is not None and (not isinstance(threads, int | np.integer) or threads < 1):
        raise ConfigError(f"threads must be a positive integer or None; got {threads!r}")
    p = _check_path(path)
    fmt = _format_of(p)
    backend: _LasBackend | _E57Backend | _PtxBackend
    if fmt == "las":
        if scan_index not in (None, 0):
            raise ScanReadError(
                f"{p}: scan_index {scan_index} is out of range: a LAS/LAZ file holds exactly one "
                "scan (index 0); remove scan_index from its config entry."
            )
        backend = _LasBackend(p)
        index = 0
        pose = None
        has_gt = backend.has_gt
    elif fmt == "e57":
        backend = _E57Backend(p, scan_index)
        index, pose, has_gt = backend.index, backend.pose, False
    else:
        backend = _PtxBackend(p, scan_index)
        index, pose, has_gt = backend.index, backend.pose, False
    if backend.n_points == 0:
        raise EmptyScanError(
            f"{p}: scan {index} holds no points (the header announces 0). Check the export."
        )
    if color == "rgb" and not backend.has_color:
        raise MissingColorError(
            f"{p}: scan {index} has no colour (no red/green/blue fields). Set `color: intensity` "
            "in its config entry to make grey images from the intensity instead."
        )
    if color == "intensity" and not backend.has_intensity:
        raise MissingColorError(
            f"{p}: scan {index} has neither colour nor intensity, so `color: intensity` cannot "
            "make grey images either."
        )
    return ScanSource(
        path=p,
        format=fmt,
        n_points=int(backend.n_points),
        has_ground_truth=has_gt,
        has_color=bool(backend.has_color),
        fields=backend.fields(),
        pose=pose,
        color=color,
        scan_index=index,
        chunk_size=int(chunk_size),
        laz_worker=laz_worker,
        threads=None if threads is None else int(threads),
        _backend=backend,
    )
