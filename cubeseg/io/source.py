"""Streaming scan sources: the reader protocol every scan format implements, and its entry points.

:func:`open_scan` inspects a scan file (header only) and returns a :class:`ScanSource`,
whose :meth:`ScanSource.chunks` yields the points in source order as dictionaries of numpy
arrays, ``chunk_size`` points at a time, so that a 20-million-point scan never has to be held
in memory at once. Each format is one module behind the :class:`ScanReader` protocol
(:mod:`cubeseg.io.las`, :mod:`cubeseg.io.e57`, :mod:`cubeseg.io.ptx`); the suffix table that
picks it is :data:`cubeseg.io.formats.SCAN_SUFFIXES`.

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

import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, Protocol

import numpy as np

from cubeseg.errors import ConfigError, EmptyScanError, MissingColorError, ScanReadError
from cubeseg.io.formats import format_of

log = logging.getLogger(__name__)

__all__ = [
    "BAD_POINTS",
    "COLOR_MODES",
    "HeaderBox",
    "MAX_RANGE_M",
    "Chunk",
    "ColorDepthChanged",
    "ReadRequest",
    "ScanReader",
    "ScanSource",
    "check_scan_index",
    "count_points",
    "count_scans",
    "open_scan",
]

#: Valid values of the ``color`` option.
COLOR_MODES: tuple[str, ...] = ("rgb", "intensity")
#: Valid values of the ``frame`` argument of :meth:`ScanSource.chunks`.
FRAMES: tuple[str, ...] = ("file", "scanner")
#: What to do with damaged points (:meth:`ScanSource.chunks`): ``"error"`` stops the read
#: with a :class:`~cubeseg.errors.ScanReadError`; ``"invalid"`` marks them ``valid=False``
#: (kept, projected nowhere, never stem) and logs how many.
BAD_POINTS: tuple[str, ...] = ("error", "invalid")
#: A point farther than this from the scanner (metres) is damaged: no terrestrial laser
#: scanner measures that far (the longest-ranging, RIEGL's VZ-6000, about 6 km).
MAX_RANGE_M = 10_000.0

#: One chunk of points: one array per field, all of the chunk's length.
Chunk = dict[str, np.ndarray]


class HeaderBox(NamedTuple):
    """One reading of the bounding box a scan file's header gives for its points.

    ``lo``/``hi`` per axis (x, y, z), the slack ``tol`` per axis a point may lie beyond
    them (rounding), and the ``frame`` the box is in: ``"file"`` or ``"scanner"`` (see
    :meth:`ScanSource.chunks`). A reader may give several readings of one header box
    where writers disagree on its meaning (E57: :mod:`cubeseg.io.e57`); a point is
    outside only when it lies outside every one.
    """

    lo: np.ndarray
    hi: np.ndarray
    tol: np.ndarray
    frame: str


class ColorDepthChanged(Exception):
    """A read with ``guess_color_depth=True`` guessed the colour depth wrong.

    LAS stores colour in 16-bit fields that hold either 8-bit or 16-bit values; the header
    does not say which. A guessing read takes the values seen so far as the answer and
    raises this when a later chunk proves the guess wrong (values above 255 after 8-bit
    chunks). The reader then knows the depth: reading again gives every chunk with the
    right rule. Formats whose header gives the colour range (E57, PTX) never raise it.
    """


@dataclass(frozen=True)
class ReadRequest:
    """One pass over a scan's points, as :meth:`ScanSource.chunks` asks a reader for it.

    Attributes
    ----------
    fields
        Names of the arrays each chunk must hold, in this order.
    color
        ``"rgb"`` or ``"intensity"`` (see :func:`open_scan`).
    chunk_size
        Points per chunk (the last one may be shorter).
    frame
        ``"file"`` or ``"scanner"`` coordinates (see :meth:`ScanSource.chunks`).
    guess_color_depth
        Read the file once even where its colour depth is unknown: a LAS reader guesses
        8 or 16 bits from the values seen so far instead of a pre-pass over the colour,
        and raises :class:`ColorDepthChanged` when the guess proves wrong. E57 and PTX
        give their colour ranges in the header: for them there is nothing to guess.
    laz_worker
        LAZ decompression in a worker process (None: automatic); LAS only.
    threads
        Decompression threads of the LAZ worker (None: every CPU); LAS only.
    """

    fields: tuple[str, ...]
    color: str
    chunk_size: int
    frame: str = "file"
    guess_color_depth: bool = False
    laz_worker: bool | None = None
    threads: int | None = None


class ScanReader(Protocol):
    """What a format module's reader offers: one scan of one file, opened (headers read)."""

    #: Number of points of the scan (every record, valid or not).
    n_points: int
    #: Index of the scan within its file (0 for LAS).
    index: int
    #: ``{"rotation": [w, x, y, z], "translation": [x, y, z]}`` from scanner to file
    #: coordinates, or None when the file gives no pose.
    pose: dict[str, list[float]] | None
    has_color: bool
    has_intensity: bool
    has_ground_truth: bool
    #: The header's bounding box of the points, as one or more :class:`HeaderBox`
    #: readings (empty where the file gives none): a point with a return outside all of
    #: them is damaged.
    bounds: tuple[HeaderBox, ...]
    #: What the box is and what slack it allows, for the damaged-points message
    #: (``"the header's bounding box"``, ``"half a scale step"``).
    bounds_label: str
    bounds_slack: str

    def fields(self) -> tuple[str, ...]:
        """Names of the arrays every chunk holds."""
        ...

    def iter_chunks(self, request: ReadRequest) -> Iterator[Chunk]:
        """Yield the points in file order as :data:`Chunk` s of ``request.fields``."""
        ...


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
    reader
        The format's reader (:class:`ScanReader`).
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
    reader: ScanReader | None = field(repr=False, default=None)
    bad_points: str = "error"
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: damaged points of the last complete pass (:meth:`chunks`), by kind
    damaged: dict[str, int] = field(default_factory=dict)

    def request(self, *, frame: str = "file", guess_color_depth: bool = False) -> ReadRequest:
        """The :class:`ReadRequest` of one pass over this source."""
        if frame not in FRAMES:
            raise ConfigError(f"frame must be one of {', '.join(map(repr, FRAMES))}; got {frame!r}")
        return ReadRequest(
            fields=self.fields, color=self.color, chunk_size=self.chunk_size, frame=frame,
            guess_color_depth=guess_color_depth, laz_worker=self.laz_worker, threads=self.threads,
        )  # fmt: skip

    def chunks(self, *, frame: str = "file", guess_color_depth: bool = False) -> Iterator[Chunk]:
        """Yield the points in source order, ``chunk_size`` at a time.

        Parameters
        ----------
        frame
            ``"file"``: coordinates as the file defines them (E57 pose and PTX
            transform applied, as a registration would place them).
            ``"scanner"``: the scanner's own coordinates (the stored local
            coordinates of E57/PTX, i.e. the pose undone; LAS: the file
            coordinates, LAS has no pose).
        guess_color_depth
            Read the file once, guessing a LAS file's colour depth instead of a pre-pass
            over its colour (see :class:`ReadRequest`); may raise :class:`ColorDepthChanged`,
            after which reading again gives every chunk with the right rule.

        Yields
        ------
        dict of str to numpy.ndarray
            One array per name in :attr:`fields`, all of the chunk's length.

        Raises
        ------
        ScanReadError
            When the file turns out to be corrupt or truncated while reading.
        ColorDepthChanged
            Only with ``guess_color_depth=True``, when the guess proved wrong.

        Notes
        -----
        Memory: about 60 bytes per point of one chunk (plus the reader's own
        buffers). LAS colour with an unknown bit depth costs one extra pass
        over the RGB layer before the first chunk (see docs/spherical.md) unless
        ``guess_color_depth``; ``color="intensity"`` costs one extra pass over the intensity.
        """
        request = self.request(frame=frame, guess_color_depth=guess_color_depth)
        assert self.reader is not None
        screen = _Screen(self, frame)
        try:
            for chunk in self.reader.iter_chunks(request):
                screen.check(chunk)
                yield chunk
        except (ColorDepthChanged, ScanReadError, EmptyScanError, MissingColorError):
            raise
        except Exception as exc:  # noqa: BLE001 - any reader failure is a read error
            first = str(exc).strip().split("\n", 1)[0]  # libE57 appends its C++ trace
            err = ScanReadError(
                f"{self.path}: reading the points failed ({type(exc).__name__}: {first}); the "
                "file is corrupt or truncated. Re-export it from the scanner software."
            )
            raise err from (exc if first == str(exc).strip() else None)
        screen.finish()


class _Screen:
    """The checks of every point a :class:`ScanSource` yields (see docs/spherical.md).

    A point that claims a return (``valid``) is damaged when a coordinate is not finite,
    when it lies farther than :data:`MAX_RANGE_M` from the scanner, or when it lies outside
    the bounding box the file's header gives (the reader's :attr:`ScanReader.bounds`: LAS/LAZ
    by more than half a scale step, E57's ``cartesianBounds`` or ``sphericalBounds``), in
    the box's own frame (an E57 box holds the scanner's coordinates, before the pose).
    ``"error"``: after the pass, a :class:`ScanReadError` with the counts. ``"invalid"``:
    such points get ``valid=False`` at once (a coordinate that is not finite or out of
    range becomes NaN: it holds no measurement), and the counts are logged.
    """

    def __init__(self, source: ScanSource, frame: str) -> None:
        self.source = source
        self.counts = {"non_finite": 0, "out_of_range": 0, "outside_bounds": 0}
        self.n = 0
        self.farthest = 0.0
        self.frame = frame
        #: the pose (scanner to file coordinates) where the two frames differ
        self.rot = self.trans = None
        if source.pose is not None:
            from cubeseg.io.pose import quaternion_to_matrix

            self.rot = quaternion_to_matrix(source.pose["rotation"])
            self.trans = np.asarray(source.pose["translation"], dtype=np.float64)
        origin = np.asarray(source.origin, dtype=np.float64)
        if frame == "file" and self.rot is not None:
            origin = self.rot @ origin + self.trans
        self.scanner = origin
        reader = source.reader
        self.bounds: tuple[HeaderBox, ...] = tuple(getattr(reader, "bounds", ()) or ())
        self.bounds_label = getattr(reader, "bounds_label", "the header's bounding box")
        self.bounds_slack = getattr(reader, "bounds_slack", "half a scale step")

    def _to(self, frame: str, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple:
        """The points ``x, y, z`` (in this pass's frame) in ``frame``."""
        if frame == self.frame or self.rot is None:
            return x, y, z
        r, t = self.rot, self.trans
        if frame == "file":  # scanner -> file: R p + t
            return tuple(r[i, 0] * x + r[i, 1] * y + r[i, 2] * z + t[i] for i in range(3))
        dx, dy, dz = x - t[0], y - t[1], z - t[2]  # file -> scanner: R^T (p - t)
        return tuple(r[0, i] * dx + r[1, i] * dy + r[2, i] * dz for i in range(3))

    def _box_holds(self, box: HeaderBox, lo: np.ndarray, hi: np.ndarray) -> bool:
        """True when every point of the axis-aligned box ``lo``..``hi`` (this pass's frame)
        lies within ``box``: in another frame, the box of its eight corners there."""
        if box.frame != self.frame and self.rot is not None:
            corners = np.array([[(lo, hi)[k >> i & 1][i] for i in range(3)] for k in range(8)])
            moved = np.stack(self._to(box.frame, *corners.T), axis=1)
            lo, hi = moved.min(axis=0), moved.max(axis=0)
        return bool(np.all(lo >= box.lo - box.tol) and np.all(hi <= box.hi + box.tol))

    def _clean(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> bool:
        """True when the chunk's box alone shows every point fine (6 reductions, no temporaries)."""
        if not len(x):
            return True
        lo = np.array([x.min(), y.min(), z.min()])
        hi = np.array([x.max(), y.max(), z.max()])  # NaN, if any, shows here
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
            return False
        reach = np.maximum(np.abs(lo - self.scanner), np.abs(hi - self.scanner))
        if float(np.sum(np.square(reach))) > MAX_RANGE_M**2:
            return False
        return not self.bounds or any(self._box_holds(b, lo, hi) for b in self.bounds)

    def check(self, chunk: Chunk) -> None:
        x, y, z = chunk["x"], chunk["y"], chunk["z"]
        self.n += len(x)
        if self._clean(x, y, z):
            return
        valid = chunk["valid"]
        finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
        with np.errstate(invalid="ignore", over="ignore"):
            d2 = (
                np.square(x - self.scanner[0])
                + np.square(y - self.scanner[1])
                + np.square(z - self.scanner[2])
            )
            far = finite & ~(d2 <= MAX_RANGE_M**2)
        bad_value = valid & (~finite | far)
        bad = bad_value.copy()
        self.counts["non_finite"] += int(np.count_nonzero(valid & ~finite))
        n_far = int(np.count_nonzero(valid & far))
        self.counts["out_of_range"] += n_far
        if n_far:
            self.farthest = max(self.farthest, float(np.sqrt(np.max(d2[valid & far]))))
        if self.bounds:
            outside = valid & ~bad_value
            for box in self.bounds:  # outside every reading of the header's box
                bx, by, bz = self._to(box.frame, x, y, z)
                lo, hi, tol = box.lo, box.hi, box.tol
                with np.errstate(invalid="ignore"):
                    outside &= (
                        (bx < lo[0] - tol[0]) | (bx > hi[0] + tol[0])
                        | (by < lo[1] - tol[1]) | (by > hi[1] + tol[1])
                        | (bz < lo[2] - tol[2]) | (bz > hi[2] + tol[2])
                    )  # fmt: skip
            self.counts["outside_bounds"] += int(np.count_nonzero(outside))
            bad |= outside
        if self.source.bad_points == "invalid" and bad.any():
            chunk["valid"] = valid & ~bad
            for k in ("x", "y", "z"):
                if not chunk[k].flags.writeable:
                    chunk[k] = chunk[k].copy()
                chunk[k][bad_value] = np.nan

    def describe(self) -> str:
        parts = []
        c = self.counts
        if c["outside_bounds"]:
            lo, hi = self.bounds[0].lo, self.bounds[0].hi
            box = ", ".join(f"{a} {lo[i]:.6g}..{hi[i]:.6g}" for i, a in enumerate("xyz"))
            parts.append(
                f"{c['outside_bounds']} outside {self.bounds_label} ({box}) by more than "
                f"{self.bounds_slack}"
            )
        if c["non_finite"]:
            parts.append(f"{c['non_finite']} with a coordinate that is not a finite number")
        if c["out_of_range"]:
            parts.append(
                f"{c['out_of_range']} farther than {MAX_RANGE_M:.0f} m from the scanner, beyond "
                f"any scanner's range (the farthest {self.farthest:.3g} m)"
            )
        return "; ".join(parts)

    def finish(self) -> None:
        total = sum(self.counts.values())
        self.source.damaged = dict(self.counts)
        if not total:
            return
        src = self.source
        what = f"{src.path}: scan {src.scan_index}: {total} of {self.n} points are damaged"
        if src.bad_points == "invalid":
            log.warning("%s (%s); marked invalid (bad_points: invalid)", what, self.describe())
            return
        raise ScanReadError(
            f"{what}: {self.describe()}. The file is corrupt or was written wrongly: copy or "
            "export it again. To go on without those points, set `bad_points: invalid` in "
            "the scan's config entry: they are then marked invalid (kept in the labelled "
            "LAZ, never stem) and counted in the log."
        )


def check_scan_index(path: Path, scan_index: int | None, n_scans: int) -> int:
    """The index of the scan to read from a file of ``n_scans`` scans; ScanReadError if none."""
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


def _check_path(path: str | os.PathLike[str]) -> tuple[Path, str]:
    p = Path(path)
    fmt = format_of(p)
    if not p.is_file():
        raise ScanReadError(f"{p}: scan file not found (or not a file). Check the scan's path.")
    return p, fmt


def _format_module(fmt: str):  # noqa: ANN202 - one of the reader modules
    from cubeseg.io import e57, las, ptx

    return {"las": las, "e57": e57, "ptx": ptx}[fmt]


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
    p, fmt = _check_path(path)
    return _format_module(fmt).count_scans(p)


def count_points(path: str | os.PathLike[str], scan_index: int | None = None) -> int:
    """Return the number of points of one scan of a scan file, reading headers only.

    The count :func:`open_scan` would stream (``ScanSource.n_points``): LAS/LAZ and E57 from
    their headers, PTX from its scan's grid (the file is scanned for newlines once). The
    workflow sizes a job's memory and runtime with it (docs/cluster.md).

    Raises
    ------
    ScanReadError
        Unknown extension, missing, corrupt or truncated file, scan_index out of range.
    """
    p, fmt = _check_path(path)
    return int(_format_module(fmt).open_reader(p, scan_index).n_points)


def open_scan(
    path: str | os.PathLike[str],
    *,
    color: str = "rgb",
    scan_index: int | None = None,
    chunk_size: int = 1_000_000,
    laz_worker: bool | None = None,
    threads: int | None = None,
    bad_points: str = "error",
    origin: tuple[float, float, float] | list[float] = (0.0, 0.0, 0.0),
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
    bad_points
        Damaged points (a coordinate that is not finite, farther than :data:`MAX_RANGE_M`
        from the scanner, outside the LAS header's bounding box or the E57 scan's bounds):
        ``"error"`` (a
        :class:`ScanReadError` at the end of the pass, with the counts) or ``"invalid"``
        (marked ``valid=False``, counted in the log; :data:`BAD_POINTS`).
    origin
        The scanner's position in the scan's own (scanner) coordinates, as the config's
        ``origin``: the centre of the range check.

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
    if bad_points not in BAD_POINTS:
        raise ConfigError(f"bad_points must be one of {', '.join(BAD_POINTS)}; got {bad_points!r}")
    p, fmt = _check_path(path)
    reader: ScanReader = _format_module(fmt).open_reader(p, scan_index)
    index = reader.index
    if reader.n_points == 0:
        raise EmptyScanError(
            f"{p}: scan {index} holds no points (the header announces 0). Check the export."
        )
    if color == "rgb" and not reader.has_color:
        raise MissingColorError(
            f"{p}: scan {index} has no colour (no red/green/blue fields). Set `color: intensity` "
            "in its config entry to make grey images from the intensity instead."
        )
    if color == "intensity" and not reader.has_intensity:
        raise MissingColorError(
            f"{p}: scan {index} has neither colour nor intensity, so `color: intensity` cannot "
            "make grey images either."
        )
    return ScanSource(
        path=p,
        format=fmt,
        n_points=int(reader.n_points),
        has_ground_truth=bool(reader.has_ground_truth),
        has_color=bool(reader.has_color),
        fields=reader.fields(),
        pose=reader.pose,
        color=color,
        scan_index=index,
        chunk_size=int(chunk_size),
        laz_worker=laz_worker,
        threads=None if threads is None else int(threads),
        reader=reader,
        bad_points=bad_points,
        origin=tuple(float(v) for v in origin),  # type: ignore[arg-type]
    )
