"""Test helpers of the readers/spherical task: small real LAS/LAZ, E57 and PTX files.

Run as a script to regenerate the committed PTX fixture::

    .venv/bin/python tests/spherical_fixtures.py
"""

from __future__ import annotations

import math
from pathlib import Path

import laspy
import numpy as np

DATA = Path(__file__).parent / "data"
PUMP_E57 = DATA / "e57-pump" / "pumpAVisualReferenceImage.e57"
PTX_FIXTURE = DATA / "ptx" / "two_scans.ptx"


def rz(deg: float) -> np.ndarray:
    """Rotation matrix about +z by ``deg`` degrees (counter-clockwise)."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def write_las(
    path: Path,
    xyz: np.ndarray,
    *,
    rgb: np.ndarray | None = None,
    intensity: np.ndarray | None = None,
    gt: bool = False,
    point_format: int | None = None,
    scale: float = 0.001,
) -> Path:
    """Write a LAS/LAZ (by extension) with laspy; rgb given as the raw 16-bit field values."""
    if point_format is None:
        point_format = 7 if rgb is not None else 6
    header = laspy.LasHeader(point_format=point_format, version="1.4")
    header.scales = [scale] * 3
    xyz = np.asarray(xyz, dtype=np.float64)
    header.offsets = np.floor(xyz.min(axis=0)) if len(xyz) else [0.0, 0.0, 0.0]
    if gt:
        header.add_extra_dims(
            [
                laspy.ExtraBytesParams("gt_label", np.uint8),
                laspy.ExtraBytesParams("tree_id", np.int32),
            ]
        )
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    n = len(xyz)
    if rgb is not None:
        las.red, las.green, las.blue = (np.asarray(rgb[:, i], dtype=np.uint16) for i in range(3))
    if intensity is not None:
        las.intensity = np.asarray(intensity, dtype=np.uint16)
    if gt:
        las.gt_label = (np.arange(n) % 3 == 0).astype(np.uint8)
        las.tree_id = (np.arange(n) % 7).astype(np.int32)
    las.write(path, laz_backend=laspy.LazBackend.Lazrs if path.suffix == ".laz" else None)
    return path


def sphere_points(n: int, seed: int = 0, r_min: float = 0.5, r_max: float = 30.0) -> np.ndarray:
    """n points at random directions and ranges around the origin."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v * rng.uniform(r_min, r_max, size=(n, 1))


# ---------------------------------------------------------------------------- PTX


def ptx_scan0() -> dict:
    """Scan 0 of the PTX fixture: 4 columns x 3 rows, colour, two no-return points,
    rotated 30 deg about z and translated to (10, -5, 1.5)."""
    cols, rows = 4, 3
    k = np.arange(cols * rows)
    c, r = k // rows, k % rows
    rng_m = 2.0 + 0.5 * c
    az = -0.6 + 0.4 * c
    el = 0.3 - 0.3 * r
    local = np.stack(
        [rng_m * np.cos(el) * np.cos(az), rng_m * np.cos(el) * np.sin(az), rng_m * np.sin(el)],
        axis=1,
    )
    intensity = 0.1 + 0.05 * k
    rgb = np.stack([10 * k, 255 - 10 * k, (7 * k) % 256], axis=1)
    zero = (k == 5) | (k == 9)  # (column 1, row 2) and (column 3, row 0)
    local[zero] = 0.0
    intensity = np.where(zero, 0.5, intensity)
    rgb[zero] = 0
    rot = rz(30.0)
    t = np.array([10.0, -5.0, 1.5])
    return {
        "cols": cols,
        "rows": rows,
        "local": np.round(local, 6),
        "intensity": np.round(intensity, 6),
        "rgb": rgb,
        "valid": ~zero,
        "rotation": rot,
        "translation": t,
    }


def ptx_scan1() -> dict:
    """Scan 1 of the PTX fixture: 2 x 2, no colour, identity transform."""
    local = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.5], [0.0, -2.0, -0.5]])
    return {
        "cols": 2,
        "rows": 2,
        "local": local,
        "intensity": np.array([0.2, 0.4, 0.6, 0.8]),
        "rgb": None,
        "valid": np.ones(4, dtype=bool),
        "rotation": np.eye(3),
        "translation": np.zeros(3),
    }


def ptx_text(scans: list[dict]) -> str:
    """Leica PTX text for the given scans (points in scanner coordinates)."""
    out: list[str] = []
    for s in scans:
        rot, t = s["rotation"], s["translation"]
        m_rowvec = rot.T  # [x y z 1] @ M convention
        out += [str(s["cols"]), str(s["rows"])]
        out.append(" ".join(f"{v:.6f}" for v in t))
        out += [" ".join(f"{v:.6f}" for v in m_rowvec[i]) for i in range(3)]
        out += [" ".join(f"{v:.6f}" for v in m_rowvec[i]) + " 0" for i in range(3)]
        out.append(" ".join(f"{v:.6f}" for v in t) + " 1")
        for i, p in enumerate(s["local"]):
            line = f"{p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {s['intensity'][i]:.6f}"
            if s["rgb"] is not None:
                line += " " + " ".join(str(int(v)) for v in s["rgb"][i])
            out.append(line)
    return "\n".join(out) + "\n"


def write_ptx(path: Path, scans: list[dict]) -> Path:
    path.write_text(ptx_text(scans))
    return path


# ---------------------------------------------------------------------------- E57


def write_e57(path: Path, scans: list[dict]) -> Path:
    """Write an E57 with pye57; each scan dict holds pye57 field arrays, an optional pose
    and optional ``box`` (lo, hi): the cartesianBounds as written (pye57 writes its own,
    the pose applied to the points' min and max corners, otherwise)."""
    from types import SimpleNamespace

    import pye57

    with pye57.E57(str(path), mode="w") as e:
        for s in scans:
            header = None
            if "box" in s:
                (x0, y0, z0), (x1, y1, z1) = s["box"]
                header = SimpleNamespace(xMinimum=x0, yMinimum=y0, zMinimum=z0,
                                         xMaximum=x1, yMaximum=y1, zMaximum=z1)  # fmt: skip
            e.write_scan_raw(
                s["data"], rotation=s.get("rotation"), translation=s.get("translation"),
                scan_header=header,
            )  # fmt: skip
    return path


if __name__ == "__main__":
    PTX_FIXTURE.parent.mkdir(parents=True, exist_ok=True)
    write_ptx(PTX_FIXTURE, [ptx_scan0(), ptx_scan1()])
    print(f"wrote {PTX_FIXTURE}")


def write_e57_spherical(
    path: Path,
    rae: np.ndarray,
    rgb16: np.ndarray,
    state: np.ndarray,
    range_max: float | None = None,
) -> Path:
    """Write an E57 scan with spherical coordinates only (range, azimuth, elevation),
    16-bit colour (colorLimits 0..65535) and sphericalInvalidState, with libE57 directly
    (pye57's writer only writes cartesian scans with 8-bit colour); with ``range_max``,
    sphericalBounds holding it as rangeMaximum (and rangeMinimum 0)."""
    import uuid

    import pye57
    from pye57 import libe57

    n = len(rae)
    with pye57.E57(str(path), mode="w") as e:
        imf = e.image_file
        scan = libe57.StructureNode(imf)
        scan.set("guid", libe57.StringNode(imf, f"{{{uuid.uuid4()}}}"))
        scan.set("name", libe57.StringNode(imf, "spherical"))
        limits = libe57.StructureNode(imf)
        for c in ("Red", "Green", "Blue"):
            limits.set(f"color{c}Minimum", libe57.IntegerNode(imf, 0))
            limits.set(f"color{c}Maximum", libe57.IntegerNode(imf, 65535))
        scan.set("colorLimits", limits)
        if range_max is not None:
            bounds = libe57.StructureNode(imf)
            bounds.set("rangeMinimum", libe57.FloatNode(imf, 0.0))
            bounds.set("rangeMaximum", libe57.FloatNode(imf, float(range_max)))
            scan.set("sphericalBounds", bounds)
        proto = libe57.StructureNode(imf)
        names = ["sphericalRange", "sphericalAzimuth", "sphericalElevation"]
        for name in names:
            proto.set(name, libe57.FloatNode(imf, 0.0, libe57.E57_DOUBLE, -1e9, 1e9))
        for c in ("Red", "Green", "Blue"):
            proto.set(f"color{c}", libe57.IntegerNode(imf, 0, 0, 65535))
            names.append(f"color{c}")
        proto.set("sphericalInvalidState", libe57.IntegerNode(imf, 0, 0, 2))
        names.append("sphericalInvalidState")
        points = libe57.CompressedVectorNode(imf, proto, libe57.VectorNode(imf, True))
        scan.set("points", points)
        e.data3d.append(scan)
        cols = {
            "sphericalRange": np.ascontiguousarray(rae[:, 0], dtype=np.float64),
            "sphericalAzimuth": np.ascontiguousarray(rae[:, 1], dtype=np.float64),
            "sphericalElevation": np.ascontiguousarray(rae[:, 2], dtype=np.float64),
            "colorRed": np.ascontiguousarray(rgb16[:, 0], dtype=np.uint16),
            "colorGreen": np.ascontiguousarray(rgb16[:, 1], dtype=np.uint16),
            "colorBlue": np.ascontiguousarray(rgb16[:, 2], dtype=np.uint16),
            "sphericalInvalidState": np.ascontiguousarray(state, dtype=np.int8),
        }
        bufs = libe57.VectorSourceDestBuffer()
        for name in names:
            bufs.append(libe57.SourceDestBuffer(imf, name, cols[name], n, True, True))
        writer = points.writer(bufs)
        writer.write(n)
        writer.close()
    return path
