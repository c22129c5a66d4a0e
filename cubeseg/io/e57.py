"""E57 scans: the reader behind :class:`cubeseg.io.source.ScanReader` for ``.e57`` (pye57).

An E57 file holds one or more scans (``/data3D``), each with its own pose, cartesian or
spherical coordinates, optional colour (scaled to 8 bits by the header's colour limits),
intensity, invalid-state flags and row/column grid, and, where the writer filled them, the
bounds of its points (``cartesianBounds``, ``sphericalBounds``), which every point read is
checked against (:attr:`E57Reader.bounds`).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from cubeseg.errors import ScanReadError
from cubeseg.io.colour import PercentileSampler, grey, scale_to_u8
from cubeseg.io.pose import apply_pose, quaternion_to_matrix
from cubeseg.io.source import Chunk, HeaderBox, ReadRequest, check_scan_index

__all__ = ["BOUNDS_REL_TOL", "E57Reader", "count_scans", "open_reader"]

log = logging.getLogger(__name__)

#: Slack of the E57 bounds check beyond half a scale step (scaled-integer coordinates),
#: relative to the box's largest coordinate: a float32 coordinate (pye57 writes them so)
#: is rounded by up to 6e-8 of its value, and a writer may take the bounds from the
#: values before that rounding. Plus 1 nm.
BOUNDS_REL_TOL = 1e-6


def brief(exc: BaseException) -> str:
    """``Type: message`` of an exception, without libE57's C++ debug trace.

    libE57's messages go on after their first line with ``**** Got an e57 exception``,
    source file names and line numbers of its own C++ code: nothing a user can act on.
    """
    text = str(exc).strip().split("\n", 1)[0].strip()
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def open_reader(path: Path, scan_index: int | None) -> E57Reader:
    """Open one scan of an E57 file (headers only)."""
    return E57Reader(path, scan_index)


def count_scans(path: Path) -> int:
    """The number of ``data3D`` entries of an E57 file."""
    import pye57

    try:
        with pye57.E57(str(path)) as e:
            return int(e.scan_count)
    except Exception as exc:  # noqa: BLE001
        raise ScanReadError(
            f"{path}: not a readable E57 file ({brief(exc)}). Check that the file is complete "
            "(not truncated) and really E57."
        ) from None  # libE57's C++ trace is no use to a user


class E57Reader:
    """One scan of an E57 file, its header read (see :class:`cubeseg.io.source.ScanReader`)."""

    has_ground_truth = False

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
                f"{path}: not a readable E57 file ({brief(exc)}). Check that the "
                "file is complete (not truncated) and really E57."
            ) from None  # libE57's C++ trace is no use to a user
        self.index = check_scan_index(path, scan_index, self.n_scans)
        try:
            header = self.e57.get_header(self.index)
            self.header = header
            self.point_fields = list(header.point_fields)
            self.n_points = int(header.point_count)
            self.proto = libe57.StructureNode(header.points.prototype())
            self.pose = self._read_pose(header)
            self.bounds = self._read_bounds()
        except ScanReadError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise ScanReadError(
                f"{path}: scan {self.index} has an unreadable header ({brief(exc)})."
            ) from None  # libE57's C++ trace is no use to a user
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

    #: Text of the damaged-points message (:class:`cubeseg.io.source.ScanReader`)
    bounds_slack = f"half a scale step or {BOUNDS_REL_TOL:g} of the box's largest coordinate"
    bounds_label = "the scan's cartesianBounds"

    def _read_bounds(self) -> tuple[HeaderBox, ...]:
        """The readings of this scan's bounds (:attr:`ScanReader.bounds`), () when unset.

        The standard (ASTM E2807; libE57's ``CartesianBounds``: "an axis-aligned box in
        local cartesian coordinates") puts ``cartesianBounds`` in the scan's own
        coordinates, before the pose. Some writers apply the pose: CloudCompare, until
        its 2020 fix (its issue 1027), wrote the box in file coordinates, and pye57
        (0.4.19) writes the pose applied to the box's two corners. A scan without a pose
        has one reading; one with a pose all three (a point is outside only when outside
        each), so that no writer's good points are refused while a coordinate gone wild
        still is. Without ``cartesianBounds``, ``sphericalBounds``' ``rangeMaximum`` R
        bounds the scanner's coordinates to the cube -R..R on each axis. A box with a non-finite value, all zeros
        (unset) or a minimum above its maximum (and no pose) is not checked.
        """
        node = self.header.node
        if node.isDefined("cartesianBounds"):
            cb = node["cartesianBounds"]
            names = [f"{a}{m}" for a in "xyz" for m in ("Minimum", "Maximum")]
            if not all(cb.isDefined(n) for n in names):
                return ()
            v = np.array([self._node_value(cb[n]) for n in names])
            lo, hi = v[0::2], v[1::2]
            fields = ("cartesianX", "cartesianY", "cartesianZ")
        elif node.isDefined("sphericalBounds") and node["sphericalBounds"].isDefined(
            "rangeMaximum"
        ):
            r = self._node_value(node["sphericalBounds"]["rangeMaximum"])
            lo, hi = np.full(3, -r), np.full(3, r)
            fields = ("sphericalRange",) * 3
            self.bounds_label = "the cube of the scan's sphericalBounds rangeMaximum"
        else:
            return ()
        unset = not (np.any(lo != 0) or np.any(hi != 0))
        if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or unset:
            log.info("%s: scan %d: the header's bounds are unset or not finite; not checked",
                     self.path, self.index)  # fmt: skip
            return ()
        half_step = np.array([self._half_step(f) for f in fields])

        def box(lo: np.ndarray, hi: np.ndarray, frame: str) -> HeaderBox:
            big = np.maximum(np.abs(lo), np.abs(hi)).max()
            return HeaderBox(lo, hi, half_step + BOUNDS_REL_TOL * big + 1e-9, frame)

        if self.pose is None or fields[0] != "cartesianX":
            if np.any(lo > hi):
                log.info("%s: scan %d: the header's bounds have a minimum above their "
                         "maximum; not checked", self.path, self.index)  # fmt: skip
                return ()
            return (box(lo, hi, "scanner"),)
        rot = quaternion_to_matrix(self.pose["rotation"])
        t = np.asarray(self.pose["translation"], dtype=np.float64)
        a, b = rot.T @ (lo - t), rot.T @ (hi - t)  # pye57's corners, the pose undone
        self.bounds_label = ("the scan's cartesianBounds (in scanner or file coordinates, "
                             "or its corners posed)")  # fmt: skip
        return (
            box(lo, hi, "scanner"),
            box(lo, hi, "file"),
            box(np.minimum(a, b), np.maximum(a, b), "scanner"),
        )

    def _half_step(self, name: str) -> float:
        """Half the scale of a scaled-integer point field, 0 for a float one."""
        if name not in self.point_fields:
            return 0.0
        node = self.proto[name]
        return 0.5 * abs(float(node.scale())) if hasattr(node, "scale") else 0.0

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
            sampler = PercentileSampler(self.n_points)
            names = [("intensity", np.float32)]
            if self.invalid_field:
                names.append((self.invalid_field, np.int8))
            for n, arrs in self._read(names, chunk):
                mask = arrs[self.invalid_field][:n] == 0 if self.invalid_field else None
                sampler.add(arrs["intensity"][:n], mask)
            self.intensity_limits = sampler.limits()
        return self.intensity_limits

    def iter_chunks(self, request: ReadRequest) -> Iterator[Chunk]:
        use_rgb = request.color == "rgb"
        limits = None if use_rgb else self._ensure_intensity_limits(request.chunk_size)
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
        if request.frame == "file" and self.pose is not None:
            rot = quaternion_to_matrix(self.pose["rotation"])
            trans = np.asarray(self.pose["translation"], dtype=np.float64)
        seen = 0
        for n, a in self._read(names, request.chunk_size):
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
                apply_pose(out, rot, trans)
            if self.has_intensity:
                out["intensity"] = a["intensity"][:n].copy()
            if use_rgb:
                for c, key in (("Red", "red"), ("Green", "green"), ("Blue", "blue")):
                    lo, hi = self.color_limits[c]  # type: ignore[misc]
                    out[key] = scale_to_u8(a[f"color{c}"][:n], lo, hi)
            else:
                assert limits is not None
                grey(out, *limits)
            if self.invalid_field:
                out["valid"] = a[self.invalid_field][:n] == 0
            else:
                out["valid"] = np.ones(n, dtype=bool)
            if self.has_grid:
                out["row_index"] = a["rowIndex"][:n].astype(np.int32)
                out["column_index"] = a["columnIndex"][:n].astype(np.int32)
            seen += n
            yield {k: out[k] for k in request.fields}
        if seen != self.n_points:
            raise ScanReadError(
                f"{self.path}: scan {self.index}: read {seen} points but the header announces "
                f"{self.n_points}; the file is truncated or corrupt."
            )
