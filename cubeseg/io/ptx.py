"""Leica PTX scans: the reader behind :class:`cubeseg.io.source.ScanReader` for ``.ptx``.

A PTX file is ASCII: one or more scans, each a 10-line header (grid size, scanner position
and axes, a 4x4 transform) and one line per grid cell, column by column (``x y z
intensity`` or with ``r g b``; ``0 0 0`` for no return). The index of the scans is built
once per file (newlines counted, point lines not parsed) and cached.
"""

from __future__ import annotations

import functools
import io
import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cubeseg.errors import ScanReadError
from cubeseg.io.colour import PercentileSampler, grey
from cubeseg.io.pose import apply_pose, matrix_to_quaternion
from cubeseg.io.source import Chunk, HeaderBox, ReadRequest, check_scan_index

__all__ = ["PtxReader", "count_scans", "open_reader"]

log = logging.getLogger(__name__)


def open_reader(path: Path, scan_index: int | None) -> PtxReader:
    """Open one scan of a PTX file (the scan index is built, the points are not parsed)."""
    return PtxReader(path, scan_index)


def count_scans(path: Path) -> int:
    """The number of concatenated scans of a PTX file."""
    return len(_ptx_index(path))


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


class PtxReader:
    """One scan of a PTX file, its header read (see :class:`cubeseg.io.source.ScanReader`)."""

    has_ground_truth = False
    #: PTX headers give no bounding box
    bounds: tuple[HeaderBox, ...] = ()
    bounds_label = bounds_slack = ""

    def __init__(self, path: Path, scan_index: int | None) -> None:
        self.path = path
        self.scans = _ptx_index(path)
        self.index = check_scan_index(path, scan_index, len(self.scans))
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
                if arr.shape != (want, s.n_values):
                    raise ScanReadError(
                        f"{self.path}: scan {self.index}: a point line between points {done} and "
                        f"{done + want} does not hold {s.n_values} numbers."
                    )
                self._check_values(arr, data, done)
                done += want
                yield arr

    def _check_values(self, arr: np.ndarray, data: bytes, done: int) -> None:
        """Refuse a short line or a non-number intensity/colour; a ``nan`` coordinate passes.

        pandas reads a missing number and a written ``nan`` alike, so the line's text tells
        them apart. A coordinate written as ``nan`` or ``inf`` is left to the point checks of
        :class:`cubeseg.io.source.ScanSource` (an error, or an invalid point).
        """
        rest = np.isnan(arr[:, 3:]).any(axis=1)
        if not rest.any():
            return
        i = int(np.flatnonzero(rest)[0])
        line = data.split(b"\n")[i].decode("utf-8", "replace").strip()
        words = line.split()
        where = f"{self.path}: scan {self.index}: point line {done + i + 1} ({line!r})"
        if len(words) != self.scan.n_values:
            raise ScanReadError(
                f"{where} holds {len(words)} values; the scan's lines hold {self.scan.n_values} "
                "numbers (x y z intensity, or x y z intensity r g b). The file is truncated or damaged: "
                "export it again."
            )
        names = ["intensity", "red", "green", "blue"]
        bad = [names[j] for j in np.flatnonzero(np.isnan(arr[i, 3:]))]
        raise ScanReadError(
            f"{where}: its {', '.join(bad)} is {words[3 + names.index(bad[0])]!r}, not a number. "
            "The file is damaged: export it again."
        )

    def _ensure_intensity_limits(self, chunk: int) -> tuple[float, float]:
        if self.intensity_limits is None:
            sampler = PercentileSampler(self.n_points)
            for arr in self._parse(chunk):
                ret = (arr[:, 0] != 0) | (arr[:, 1] != 0) | (arr[:, 2] != 0)
                sampler.add(arr[:, 3], ret)
            self.intensity_limits = sampler.limits()
        return self.intensity_limits

    def iter_chunks(self, request: ReadRequest) -> Iterator[Chunk]:
        use_rgb = request.color == "rgb"
        limits = None if use_rgb else self._ensure_intensity_limits(request.chunk_size)
        rows = self.scan.rows
        start = 0
        for arr in self._parse(request.chunk_size):
            n = len(arr)
            out: Chunk = {
                "x": np.ascontiguousarray(arr[:, 0]),
                "y": np.ascontiguousarray(arr[:, 1]),
                "z": np.ascontiguousarray(arr[:, 2]),
                "intensity": arr[:, 3].astype(np.float32),
            }
            out["valid"] = (out["x"] != 0) | (out["y"] != 0) | (out["z"] != 0)
            if request.frame == "file" and self.pose is not None:
                apply_pose(out, self.rotation, self.translation)
            if use_rgb:
                for j, key in ((4, "red"), (5, "green"), (6, "blue")):
                    out[key] = np.clip(np.rint(arr[:, j]), 0, 255).astype(np.uint8)
            else:
                assert limits is not None
                grey(out, *limits)
            k = np.arange(start, start + n, dtype=np.int64)
            # PTX order: column by column, each column top to bottom
            out["column_index"] = (k // rows).astype(np.int32)
            out["row_index"] = (k % rows).astype(np.int32)
            start += n
            yield {key: out[key] for key in request.fields}
