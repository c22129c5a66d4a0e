"""LAS and LAZ scans: the reader behind :class:`cubeseg.io.source.ScanReader` for ``.las``/``.laz``.

Colour: LAS stores 16-bit colour fields that hold 8-bit or 16-bit values; the reader finds
out which by a pre-pass over the colour layer, or guesses (``guess_color_depth``, see
:class:`~cubeseg.io.source.ReadRequest`). LAZ files of more than two chunks are decompressed
by a worker process (:mod:`cubeseg.io.lazworker`).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import laspy
import numpy as np

from cubeseg import kernels
from cubeseg.errors import ScanReadError
from cubeseg.io import lazworker
from cubeseg.io.colour import grey, percentiles_from_histogram
from cubeseg.io.source import Chunk, ColorDepthChanged, HeaderBox, ReadRequest

__all__ = ["LasReader", "count_scans", "open_reader", "unpack_las"]

log = logging.getLogger(__name__)


def open_reader(path: Path, scan_index: int | None) -> LasReader:
    """Open a LAS/LAZ file (header only); a LAS file holds exactly one scan."""
    if scan_index not in (None, 0):
        raise ScanReadError(
            f"{path}: scan_index {scan_index} is out of range: a LAS/LAZ file holds exactly one "
            "scan (index 0); remove scan_index from its config entry."
        )
    return LasReader(path)


def count_scans(path: Path) -> int:
    """1, once the header has been checked."""
    LasReader(path)
    return 1


def unpack_las(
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


class LasReader:
    """One LAS/LAZ file, its header read (see :class:`cubeseg.io.source.ScanReader`)."""

    index = 0
    pose = None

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
                lo = np.array(header.mins, dtype=np.float64)
                hi = np.array(header.maxs, dtype=np.float64)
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
        self.has_ground_truth = "gt_label" in dims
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
        #: the header's bounding box, checked for every point by
        #: :class:`cubeseg.io.source.ScanSource` with a slack of half a scale step (a
        #: coordinate rounded to the file's integers) and a tiny epsilon; empty where the
        #: header's box is unset (all zeros: some writers leave it so)
        self.bounds: tuple[HeaderBox, ...] = ()
        self.bounds_label = "the header's bounding box"
        self.bounds_slack = "half a scale step"
        if self.n_points and (np.any(lo != 0) or np.any(hi != 0)):
            tol = 0.5 * np.abs(self.scales) + 1e-9 + 1e-12 * np.maximum(np.abs(lo), np.abs(hi))
            self.bounds = (HeaderBox(lo, hi, tol, "file"),)  # LAS has no pose
        elif self.n_points:
            log.info("%s: the header's bounding box is all zeros; not checked", path)
        self.color_shift: int | None = None  # 0: 8-bit values as they are, 8: >> 8
        self.intensity_limits: tuple[float, float] | None = None

    def fields(self) -> tuple[str, ...]:
        f = ["x", "y", "z", "red", "green", "blue"]
        if self.has_intensity:
            f.append("intensity")
        f.append("valid")
        if self.has_ground_truth:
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
            self.intensity_limits = percentiles_from_histogram(hist)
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
        """Run :func:`unpack_las` on two records, so that its kernel is ready (numba's loads)."""
        pts = laspy.ScaleAwarePointRecord.zeros(2, header=self.header)
        unpack_las(
            pts, self.scales, self.offsets, rgb=use_rgb, intensity=self.has_intensity,
            extra=self.gt_fields,
        )  # fmt: skip

    def _records(self, request: ReadRequest, use_rgb: bool) -> Iterator[Any]:
        """Point records in file order, ``request.chunk_size`` at a time, each valid until the next.

        Compressed files of more than two chunks are decompressed by a worker process
        (:mod:`cubeseg.io.lazworker`; lazrs holds the GIL, so in this process the caller's
        work could not overlap with it), unless ``request.laz_worker`` says otherwise.
        """
        sel = self._selection(use_rgb)
        use_worker = request.laz_worker
        if use_worker is None:
            use_worker = self.n_points > 2 * request.chunk_size
        worker = None
        if self.is_compressed and use_worker and lazworker.available():
            try:
                worker = lazworker.LazWorker(
                    self.path, chunk_size=request.chunk_size, selection=int(sel),
                    threads=request.threads, header=self.header,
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
            yield from reader.chunk_iterator(request.chunk_size)

    def iter_chunks(self, request: ReadRequest) -> Iterator[Chunk]:
        n_chunk = request.chunk_size
        use_rgb = request.color == "rgb"
        if use_rgb and not request.guess_color_depth:
            self._ensure_color_shift(n_chunk)
        limits = None if use_rgb else self._ensure_intensity_limits(n_chunk)
        seen = 0
        assumed_8bit = False
        extra, scales, offsets = self.gt_fields, self.scales, self.offsets
        with contextlib.closing(self._records(request, use_rgb)) as records:
            for pts in records:
                n = len(pts)
                if n == 0:
                    continue
                out, peak = unpack_las(
                    pts, scales, offsets, rgb=use_rgb, intensity=self.has_intensity, extra=extra
                )
                if use_rgb:
                    shift = self.color_shift
                    if shift is None:  # optimistic guess, decided on the data seen so far
                        if peak > 255:
                            if assumed_8bit:
                                self.color_shift = 8
                                raise ColorDepthChanged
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
                    grey(out, *limits)
                out["valid"] = np.ones(n, dtype=bool)
                seen += n
                yield {k: out[k] for k in request.fields}
        if assumed_8bit and self.color_shift is None:
            self.color_shift = 0
        if seen != self.n_points:
            raise ScanReadError(
                f"{self.path}: truncated or corrupt file: read {seen} points but the header "
                f"announces {self.n_points}. Copy or export the file again."
            )
