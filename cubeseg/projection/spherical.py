"""The ``spherical`` stage: scanner-centred spherical coordinates of every point (paper Eq. 1-3).

For each point p (file coordinates) the stage computes scanner-centred
coordinates p' (undoing the scan's pose, then the configured origin and yaw)
and

* range   r = sqrt(x'^2 + y'^2 + z'^2)                       (Eq. 1)
* azimuth a = atan2(y', x') in [-pi, pi)                      (Eq. 2, sign-preserving form)
* polar   t = arccos(z' / r) in [0, pi]                        (Eq. 3)

and streams them, with colour, intensity and ground truth, into the Parquet
file described in docs/spherical.md (``results/spherical/{scan}.parquet``).
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from cubeseg import kernels
from cubeseg.errors import ConfigError, EmptyScanError, MissingColorError
from cubeseg.io.files import atomic_output, sha256_file
from cubeseg.io.source import COLOR_MODES, ColorDepthChanged, ScanSource, open_scan
from cubeseg.io.stores import (
    PARQUET_COMPRESSION,
    SphericalWriter,
    parquet_row_groups,
    spherical_metadata,
    spherical_schema,
    to_arrow,
)
from cubeseg.progress import Progress

__all__ = [
    "SphericalSettings",
    "to_scanner_frame",
    "cartesian_to_spherical",
    "spherical_to_cartesian",
    "write_spherical",
]

log = logging.getLogger(__name__)

_PI32 = np.float32(np.pi)


def to_scanner_frame(
    x: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    yaw_deg: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return p' = Rz(-yaw) (p - origin), element-wise on float64 arrays.

    Parameters
    ----------
    x, y, z
        Coordinates (m), any equal shapes.
    origin
        Scanner position in the same coordinates.
    yaw_deg
        Scanner heading (degrees, counter-clockwise about +z): the direction
        that becomes +x after the transform.

    Returns
    -------
    tuple of numpy.ndarray
        x', y', z' (float64). The inputs are returned unchanged (no copy)
        when origin is 0 and yaw is 0.
    """
    ox, oy, oz = (float(v) for v in origin)
    if ox or oy or oz:
        x, y, z = x - ox, y - oy, z - oz
    if yaw_deg:
        c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
        x, y = c * x + s * y, c * y - s * x
    return x, y, z


def cartesian_to_spherical(
    x: np.ndarray, y: np.ndarray, z: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Range, azimuth and polar angle of scanner-centred points (paper Eq. 1-3).

    Parameters
    ----------
    x, y, z
        Scanner-centred coordinates (m), float64, one shape.

    Returns
    -------
    range : numpy.ndarray
        float32, metres, ``sqrt(x^2 + y^2 + z^2)``.
    azimuth : numpy.ndarray
        float32, radians, ``atan2(y, x)`` in ``[-pi, pi)`` (pi as float32;
        +pi is folded onto -pi). 0 along +x, +pi/2 along +y.
    polar : numpy.ndarray
        float32, radians, ``arccos(z / range)`` in ``[0, pi]``: 0 straight up,
        pi/2 horizontal, pi straight down. NaN where range is 0 or not finite.

    Notes
    -----
    Computed in float64 and rounded once to float32. The range and ``z / range`` come
    from one compiled pass (no temporaries; :mod:`cubeseg.kernels`); ``arctan2`` and
    ``arccos`` are numpy's vectorised ones. Results are identical to the plain numpy
    expressions.
    """
    shape = np.shape(x)
    x, y, z = (np.ascontiguousarray(a, dtype=np.float64).reshape(-1) for a in (x, y, z))
    r32 = np.empty(x.shape, dtype=np.float32)
    c = np.empty(x.shape, dtype=np.float64)
    kernels.range_cos(x, y, z, r32, c)
    az = np.arctan2(y, x).astype(np.float32)
    az[az >= _PI32] = -_PI32
    polar = np.arccos(c).astype(np.float32)
    return r32.reshape(shape), az.reshape(shape), polar.reshape(shape)


def spherical_to_cartesian(
    range_: np.ndarray, azimuth: np.ndarray, polar: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`cartesian_to_spherical` (float64 results)."""
    r = np.asarray(range_, dtype=np.float64)
    a = np.asarray(azimuth, dtype=np.float64)
    t = np.asarray(polar, dtype=np.float64)
    st = np.sin(t)
    return r * st * np.cos(a), r * st * np.sin(a), r * np.cos(t)


class _ColourRange:
    """The least and greatest red, green, blue (and intensity) of the valid points seen."""

    CHANNELS = ("red", "green", "blue", "intensity")

    def __init__(self) -> None:
        self.lo: dict[str, float] = {}
        self.hi: dict[str, float] = {}

    def add(self, chunk: dict[str, np.ndarray], valid: np.ndarray) -> None:
        every = bool(valid.all())
        if not every and not valid.any():
            return
        for k in self.CHANNELS:
            if k not in chunk:
                continue
            a = chunk[k] if every else chunk[k][valid]
            lo, hi = float(np.nanmin(a)), float(np.nanmax(a))
            self.lo[k] = min(lo, self.lo.get(k, lo))
            self.hi[k] = max(hi, self.hi.get(k, hi))

    def constant(self, k: str) -> bool:
        return k in self.lo and self.lo[k] == self.hi[k]

    def check(self, source: ScanSource, color: str, n_valid: int) -> None:
        """MissingColorError when the colour source holds one value for every valid point."""
        if not all(self.constant(k) for k in ("red", "green", "blue")):
            return
        where = f"{source.path}: scan {source.scan_index}"
        varies = "intensity" in self.lo and not self.constant("intensity")
        if color == "rgb":
            rgb = tuple(int(self.lo[k]) for k in ("red", "green", "blue"))
            hint = (
                "set `color: intensity` in its config entry: its intensity varies "
                f"({self.lo['intensity']:g} to {self.hi['intensity']:g})"
                if varies
                else "the file has no intensity that varies either"
            )
            raise MissingColorError(
                f"{where}: every one of its {n_valid} valid points has the colour {rgb}: the "
                "colour carries no information, and faces made from it would show nothing "
                "while the network still labelled them. Export the scan with its colour "
                f"(colourised in the scanner software), or {hint}."
            )
        value = self.lo.get("intensity", float("nan"))
        alt = (
            "set `color: rgb` in its config entry (the file has colour)"
            if source.reader is not None and getattr(source.reader, "has_color", False)
            else "export the scan with its intensity or colour"
        )
        raise MissingColorError(
            f"{where}: every one of its {n_valid} valid points has the intensity {value:g}: "
            "`color: intensity` would make faces of one flat grey that show nothing while "
            f"the network still labelled them (a scanner that recorded no intensity). Use "
            f"another colour source: {alt}."
        )


def _write_pass(
    source: ScanSource,
    tmp: Path,
    *,
    origin: Sequence[float],
    yaw_deg: float,
    min_range: float,
    compression: str,
    metadata: dict[str, str],
    sha256: Future[str],
) -> tuple[int, int]:
    """Stream the whole scan into ``tmp``; return (n_points, n_valid)."""
    schema = spherical_schema(source.fields)
    names = schema.names
    counts = {"valid": 0}
    colour = _ColourRange()

    def to_batch(item: tuple[dict[str, np.ndarray], int]) -> pa.RecordBatch:
        # runs in the writer thread: numpy and Arrow release the GIL, so this overlaps with
        # decompressing the next chunk in the caller's thread
        chunk, start = item
        n = len(chunk["x"])
        x, y, z = to_scanner_frame(chunk["x"], chunk["y"], chunk["z"], origin, yaw_deg)
        rng, az, polar = cartesian_to_spherical(x, y, z)
        valid = chunk["valid"] & (rng >= np.float32(min_range)) & (rng < np.inf)
        counts["valid"] += int(np.count_nonzero(valid))
        colour.add(chunk, valid)
        cols = {
            "point_id": np.arange(start, start + n, dtype=np.uint64),
            "x": x,
            "y": y,
            "z": z,
            "range": rng,
            "azimuth": az,
            "polar": polar,
            "valid": valid,
        }
        arrays = [to_arrow(cols[k] if k in cols else chunk[k], schema.field(k).type) for k in names]
        return pa.RecordBatch.from_arrays(arrays, schema=schema)

    writer = SphericalWriter(tmp, schema, compression, to_batch)
    n_total = 0
    progress = Progress(f"reading {Path(source.path).name}", int(source.n_points), logger=log)
    try:
        for chunk in source.chunks(frame="scanner", guess_color_depth=True):
            writer.add((chunk, n_total))
            n_total += len(chunk["x"])
            progress.update(len(chunk["x"]))
        writer.finish()
    except BaseException:
        writer.abort()
        raise
    progress.close()
    n_valid = counts["valid"]
    metadata = {
        **metadata,
        "cubeseg.source_sha256": sha256.result(),
        "cubeseg.n_points": str(n_total),
        "cubeseg.n_valid": str(n_valid),
    }
    if n_total == 0:
        writer.abort()
        raise EmptyScanError(f"{source.path}: scan {source.scan_index} holds no points.")
    if n_valid == 0:
        writer.abort()
        raise EmptyScanError(
            f"{source.path}: scan {source.scan_index}: none of its {n_total} points is valid "
            f"(every point has no return, a non-finite coordinate or a range below "
            f"min_range={min_range} m). Check the file, its origin and projection.min_range."
        )
    try:
        colour.check(source, source.color, n_valid)
    except MissingColorError:
        writer.abort()
        raise
    writer.close(metadata)
    return n_total, n_valid


@dataclass(frozen=True)
class SphericalSettings:
    """The settings of :func:`write_spherical`: how one scan is read (config
    ``scans.NAME``: ``origin``, ``yaw_deg``, ``color``, ``scan_index``, ``bad_points``) and
    ``projection.min_range``.

    Attributes
    ----------
    origin
        Scanner position in the scan's coordinates (after undoing an E57/PTX pose).
    yaw_deg
        Scanner heading in the scan's coordinates (degrees).
    color
        ``"rgb"`` or ``"intensity"`` (see :func:`cubeseg.io.source.open_scan`).
    scan_index
        Scan of a multi-scan E57/PTX file.
    min_range
        Points closer than this (m) are flagged ``valid=False``.
    bad_points
        ``"error"``: damaged points (a coordinate not finite, farther than
        :data:`cubeseg.io.source.MAX_RANGE_M` from the scanner, outside a LAS header's
        bounding box or an E57 scan's bounds) stop the stage; ``"invalid"``: they are marked
        ``valid=False`` and counted (``n_damaged``, and a warning in the log). See
        docs/spherical.md.
    """

    origin: Sequence[float] = (0, 0, 0)
    yaw_deg: float = 0.0
    color: str = "rgb"
    scan_index: int | None = None
    min_range: float = 0.1
    bad_points: str = "error"

    @classmethod
    def from_config(
        cls, settings: Mapping[str, Any], pose_file: str | os.PathLike[str] | None = None
    ) -> SphericalSettings:
        """The settings of a mapping of them (an unknown key raises TypeError); with
        ``pose_file`` (a synthetic station's ``results/scans/{scan}.pose.json``) its
        ``origin`` and ``yaw_deg`` replace the mapping's."""
        values = dict(settings)
        if pose_file is not None:
            from cubeseg.io.pose import read_station_pose

            pose = read_station_pose(pose_file)
            values.update(origin=[float(v) for v in pose.origin], yaw_deg=float(pose.yaw_deg))
        return cls(**values)


def write_spherical(
    scan_path: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    settings: SphericalSettings | None = None,
    *,
    scan_name: str,
    chunk_size: int = 1_000_000,
    compression: str = PARQUET_COMPRESSION,
    threads: int | None = None,
) -> dict[str, Any]:
    """Convert one scan to the spherical Parquet file (paper Eq. 1-3), streaming.

    Parameters
    ----------
    scan_path
        LAS/LAZ, E57 or PTX file.
    out_path
        Output ``.parquet``; written atomically (nothing is left there on failure).
    scan_name
        Name of the scan in the config (stored as ``cubeseg.scan``).
    settings
        How the scan is read, :class:`SphericalSettings` (origin, heading, colour, scan of a
        multi-scan file, minimum range, damaged points); ``None``: the defaults.
    chunk_size
        Points read per chunk.
    compression
        Parquet codec (``"none"``, ``"snappy"``, ``"lz4"``, ``"zstd"``).
    threads
        Decompression threads of the LAZ worker (the rule's ``threads``); None: every CPU.

    Returns
    -------
    dict
        Summary: ``scan``, ``source``, ``out_path``, ``format``, ``scan_index``,
        ``color``, ``n_points``, ``n_valid``, ``n_invalid``, ``n_damaged`` (by kind),
        ``row_groups``, ``source_sha256``, ``pose``, ``seconds``.

    Raises
    ------
    ScanReadError
        Unknown extension, missing/corrupt/truncated file, scan_index out of range,
        damaged points (with ``bad_points="error"``).
    EmptyScanError
        No point, or no valid point.
    MissingColorError
        ``color="rgb"`` for a scan without colour; a colour source that holds one value
        for every valid point (one RGB colour, or one intensity with
        ``color="intensity"``).
    ConfigError
        Invalid option value.

    Notes
    -----
    Memory: a few chunks at a time, independent of the scan size: the chunk
    being read, up to two queued chunks, the one being converted (about
    130 bytes per point with temporaries) and one pending row group; about
    0.4 GB peak RSS at the default chunk size (measured on 5 M and 20 M
    points). The file is read once (LAS/LAZ colour whose bit depth is only
    revealed late in the file causes one restart, see docs/spherical.md).
    Processes and threads: a compressed LAZ of more than two chunks is
    decompressed by a worker process (:mod:`cubeseg.io.lazworker`; lazrs holds
    the GIL, so in this process nothing could run beside it) into shared
    memory, two chunks ahead; the caller's thread unpacks the records (E57
    and PTX: decompresses/parses them); a writer thread computes Eq. 1-3
    and encodes Parquet (numpy and Arrow release the GIL); a third hashes
    the file.
    """
    t0 = time.perf_counter()
    cfg = SphericalSettings() if settings is None else settings
    origin, yaw_deg, color, min_range = cfg.origin, cfg.yaw_deg, cfg.color, cfg.min_range
    if color not in COLOR_MODES:
        raise ConfigError(f"color must be one of {', '.join(COLOR_MODES)}; got {color!r}")
    try:
        origin_f = [float(v) for v in origin]
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"origin must be 3 numbers [x, y, z]; got {origin!r}") from exc
    if len(origin_f) != 3 or not all(map(math.isfinite, origin_f)):
        raise ConfigError(f"origin must be 3 finite numbers [x, y, z]; got {origin!r}")
    if not math.isfinite(float(yaw_deg)):
        raise ConfigError(f"yaw_deg must be a finite number; got {yaw_deg!r}")
    if not (float(min_range) >= 0):
        raise ConfigError(f"min_range must be >= 0 (metres); got {min_range!r}")
    codecs = ("none", "snappy", "lz4", "zstd", "gzip", "brotli")
    if compression not in codecs:
        raise ConfigError(f"compression must be one of {', '.join(codecs)}; got {compression!r}")

    source = open_scan(
        scan_path, color=color, scan_index=cfg.scan_index, chunk_size=chunk_size,
        threads=threads, bad_points=cfg.bad_points, origin=origin_f,
    )  # fmt: skip
    from cubeseg import __version__

    with ThreadPoolExecutor(max_workers=1) as pool:
        digest = pool.submit(sha256_file, source.path)
        with atomic_output(out_path) as tmp:
            base = spherical_metadata(
                scan_name, source, origin=origin_f, yaw_deg=yaw_deg, color=color,
                version=__version__, min_range=min_range,
            )  # fmt: skip
            kwargs: dict[str, Any] = {
                "origin": origin_f,
                "yaw_deg": float(yaw_deg),
                "min_range": float(min_range),
                "compression": compression,
            }
            try:
                n_points, n_valid = _write_pass(source, tmp, metadata=base, sha256=digest, **kwargs)
            except ColorDepthChanged:
                log.info(
                    "%s: colour values above 255 appeared after the first chunks: the file holds "
                    "16-bit colour; writing again with 16-to-8-bit conversion",
                    source.path,
                )
                tmp.unlink(missing_ok=True)
                n_points, n_valid = _write_pass(source, tmp, metadata=base, sha256=digest, **kwargs)
            sha = digest.result()
    summary = {
        "scan": str(scan_name),
        "source": str(source.path),
        "out_path": str(out_path),
        "format": source.format,
        "scan_index": source.scan_index,
        "color": color,
        "n_points": n_points,
        "n_valid": n_valid,
        "n_invalid": n_points - n_valid,
        "n_damaged": dict(source.damaged),
        "row_groups": parquet_row_groups(out_path),
        "source_sha256": sha,
        "pose": source.pose,
        "seconds": round(time.perf_counter() - t0, 3),
    }
    log.info(
        "spherical %s: %d points (%d valid, %d invalid) from %s -> %s in %.2f s",
        scan_name,
        n_points,
        n_valid,
        n_points - n_valid,
        source.path,
        out_path,
        summary["seconds"],
    )
    return summary
