"""A minimal OGC GeoPackage writer: one layer of 3D points with attributes (sqlite3 only).

A GeoPackage (the OGC GeoPackage Encoding Standard; this module writes version 1.3) is an
SQLite database with a few required tables: ``gpkg_spatial_ref_sys`` (the coordinate
systems), ``gpkg_contents`` (the layers) and ``gpkg_geometry_columns``, plus one table per
feature layer whose geometry column holds GeoPackage binary geometries (a small header,
then ISO WKB). This module writes
exactly that, without GDAL: :func:`write_points_gpkg` for the tree inventory
(``docs/inventory.md``), and :func:`crs_from_las_header`, which finds a LAS file's
coordinate system (its WKT VLR, or the EPSG code of its GeoTIFF keys).

QGIS, GDAL/OGR (``ogrinfo``), pyogrio and geopandas open the file directly; the tests read
it back with pyogrio (GDAL).
"""

from __future__ import annotations

import math
import os
import re
import sqlite3
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from cubeseg.io.files import atomic_output

__all__ = ["LasCrs", "crs_from_las_header", "write_points_gpkg"]

#: ``PRAGMA application_id`` of a GeoPackage ("GPKG") and ``user_version`` of version 1.3
#: (what we write needs nothing of 1.4, and GDAL before 3.7 warns on 1.4 files).
APPLICATION_ID = 0x47504B47
USER_VERSION = 10300

#: srs_id of a layer in an undefined Cartesian system (required row of every GeoPackage).
UNDEFINED_CARTESIAN = -1
#: srs_id given to a CRS that has a WKT but no EPSG code.
CUSTOM_SRS_ID = 100000

_WGS84_WKT = (
    'GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563,'
    'AUTHORITY["EPSG","7030"]],AUTHORITY["EPSG","6326"]],PRIMEM["Greenwich",0,'
    'AUTHORITY["EPSG","8901"]],UNIT["degree",0.0174532925199433,AUTHORITY["EPSG","9122"]],'
    'AXIS["Latitude",NORTH],AXIS["Longitude",EAST],AUTHORITY["EPSG","4326"]]'
)


@dataclass(frozen=True)
class LasCrs:
    """The coordinate system of a LAS file.

    Attributes
    ----------
    wkt
        The WKT of the file's WKT VLR, or None (a file with GeoTIFF keys only).
    epsg
        The EPSG code: the top-level ``AUTHORITY``/``ID`` of the WKT, or the GeoTIFF keys'
        ProjectedCSTypeGeoKey (3072) or GeographicTypeGeoKey (2048); None when unknown.
    name
        A name for the GeoPackage's ``srs_name``.
    """

    wkt: str | None
    epsg: int | None
    name: str


def _wkt_epsg(wkt: str) -> int | None:
    """The EPSG code of a WKT's top-level object (its last AUTHORITY/ID), or None."""
    s = wkt.strip().rstrip("\x00").rstrip()
    wkt1 = re.search(r'AUTHORITY\[\s*"EPSG"\s*,\s*"?(\d+)"?\s*\]\s*\]\s*$', s, re.IGNORECASE)
    if wkt1:
        return int(wkt1.group(1))
    wkt2 = re.search(r'ID\[\s*"EPSG"\s*,\s*(\d+)\s*(?:,[^\]]*)?\]\s*\]\s*$', s, re.IGNORECASE)
    return int(wkt2.group(1)) if wkt2 else None


def _wkt_name(wkt: str) -> str:
    m = re.match(r'\s*[A-Z_0-9]+\[\s*"([^"]*)"', wkt)
    return m.group(1) if m else "scan CRS"


def crs_from_las_header(header: Any) -> LasCrs | None:
    """The coordinate system a LAS/LAZ header declares, or None when it has none.

    Parameters
    ----------
    header
        A ``laspy.LasHeader`` (``laspy.open(path).header``).

    Notes
    -----
    Reads the OGC WKT VLR (``LASF_Projection`` 2112; the EVLR of LAS 1.4 files too) first,
    then the GeoTIFF GeoKeyDirectory (34735). No PROJ database is needed: a GeoTIFF-only
    file gives its EPSG code (a user-defined 32767 counts as none).
    """
    from laspy.vlrs.known import GeoKeyDirectoryVlr, WktCoordinateSystemVlr

    records = list(header.vlrs) + list(getattr(header, "evlrs", None) or [])
    for v in records:
        if isinstance(v, WktCoordinateSystemVlr):
            wkt = v.string.rstrip("\x00").strip()
            if wkt:
                return LasCrs(wkt=wkt, epsg=_wkt_epsg(wkt), name=_wkt_name(wkt))
    for v in records:
        if isinstance(v, GeoKeyDirectoryVlr):
            keys = {int(k.id): int(k.value_offset) for k in v.geo_keys if k.tiff_tag_location == 0}
            for key in (3072, 2048):
                code = keys.get(key)
                if code and code != 32767:
                    return LasCrs(wkt=None, epsg=code, name=f"EPSG:{code}")
    return None


def _point_blob(x: float, y: float, z: float, srs_id: int) -> bytes | None:
    """GeoPackage binary of a POINT Z: header (no envelope, little endian), then ISO WKB."""
    if not (math.isfinite(x) and math.isfinite(y)):
        return None
    z = z if math.isfinite(z) else float("nan")
    header = b"GP" + struct.pack("<BBi", 0, 0b00000001, srs_id)
    return header + struct.pack("<BI3d", 1, 1001, x, y, z)


_SQL_TYPES = {"i": "INTEGER", "u": "INTEGER", "b": "BOOLEAN", "f": "DOUBLE"}


def _sql_value(v: Any) -> Any:
    if isinstance(v, float | np.floating):
        return None if not math.isfinite(float(v)) else float(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    if v is None or (isinstance(v, str) and v == ""):
        return None
    return v


def _insert_srs(cur: sqlite3.Cursor, crs: LasCrs | None, srs: tuple[int, str | None]) -> None:
    """The three systems every GeoPackage defines, and the scan's own when it has one."""
    cur.executemany(
        "INSERT INTO gpkg_spatial_ref_sys VALUES (?, ?, ?, ?, ?, ?)",
        [
            (
                "Undefined Cartesian SRS",
                -1,
                "NONE",
                -1,
                "undefined",
                "undefined Cartesian coordinate reference system",
            ),
            (
                "Undefined geographic SRS",
                0,
                "NONE",
                0,
                "undefined",
                "undefined geographic coordinate reference system",
            ),
            (
                "WGS 84 geodetic",
                4326,
                "EPSG",
                4326,
                _WGS84_WKT,
                "longitude/latitude coordinates in decimal degrees on the WGS 84 spheroid",
            ),
        ],  # fmt: skip
    )
    if crs is not None and srs[0] != 4326:
        cur.execute(
            "INSERT INTO gpkg_spatial_ref_sys VALUES (?, ?, ?, ?, ?, ?)",
            (crs.name, srs[0], srs[1], srs[0], crs.wkt or "undefined",
             "the scan's coordinate system (LAS header)"),
        )  # fmt: skip


def _insert_features(
    cur: sqlite3.Cursor,
    layer: str,
    table: pd.DataFrame,
    columns: list[str],
    xyz: tuple[np.ndarray, np.ndarray, np.ndarray],
    srs_id: int,
) -> None:
    """One feature per row: its point geometry and the attribute columns."""
    x, y, z = xyz
    names = ", ".join(["geom"] + [f'"{c}"' for c in columns])
    marks = ", ".join(["?"] * (len(columns) + 1))
    values = [table[c].tolist() for c in columns]
    rows = [
        (_point_blob(float(x[i]), float(y[i]), float(z[i]), srs_id),
         *(_sql_value(v[i]) for v in values))
        for i in range(len(table))
    ]  # fmt: skip
    cur.executemany(f'INSERT INTO "{layer}" ({names}) VALUES ({marks})', rows)


def write_points_gpkg(
    path: str | os.PathLike[str],
    table: pd.DataFrame,
    *,
    layer: str = "trees",
    crs: LasCrs | None = None,
    xyz_columns: tuple[str, str, str] = ("x", "y", "z"),
    identifier: str | None = None,
) -> None:
    """Write a table as a GeoPackage layer of 3D points, atomically.

    Parameters
    ----------
    path
        Output ``.gpkg``; replaced when it exists.
    table
        One row per feature; every column becomes an attribute (integers INTEGER, floats
        DOUBLE with NaN as NULL, the rest TEXT with empty strings as NULL).
    layer
        Table name of the layer (letters, digits and ``_``).
    crs
        The coordinate system (:func:`crs_from_las_header`); None: GeoPackage's undefined
        Cartesian system (srs_id -1).
    xyz_columns
        The columns holding each point's coordinates.
    identifier
        Human-readable layer title (``gpkg_contents.identifier``); default ``layer``.

    Raises
    ------
    ValueError
        A bad layer name, or a coordinate column missing.
    """
    if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", layer):
        raise ValueError(f"layer name {layer!r}: use letters, digits and '_' only")
    missing = [c for c in xyz_columns if c not in table.columns]
    if missing:
        raise ValueError(f"the table lacks coordinate column(s) {missing}")
    if crs is None:
        srs = (UNDEFINED_CARTESIAN, None)
    elif crs.epsg is not None:
        srs = (crs.epsg, "EPSG")
    else:
        srs = (CUSTOM_SRS_ID, "NONE")
    srs_id = srs[0]
    x, y, z = (table[c].to_numpy(np.float64) for c in xyz_columns)
    finite = np.isfinite(x) & np.isfinite(y)
    bounds = (
        (float(x[finite].min()), float(y[finite].min()), float(x[finite].max()),
         float(y[finite].max()))
        if finite.any() else (None, None, None, None)
    )  # fmt: skip
    columns = [c for c in table.columns if c.lower() not in ("fid", "geom")]
    col_sql = []
    for c in columns:
        kind = table[c].dtype.kind
        col_sql.append(f'"{c}" {_SQL_TYPES.get(kind, "TEXT")}')
    with atomic_output(path) as tmp:
        con = sqlite3.connect(str(tmp))
        try:
            cur = con.cursor()
            cur.execute(f"PRAGMA application_id = {APPLICATION_ID}")
            cur.execute(f"PRAGMA user_version = {USER_VERSION}")
            cur.executescript(_CORE_TABLES)
            _insert_srs(cur, crs, srs)
            cur.execute(
                f'CREATE TABLE "{layer}" (fid INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, '
                f"geom POINT{''.join(', ' + s for s in col_sql)})"
            )
            cur.execute(
                "INSERT INTO gpkg_contents (table_name, data_type, identifier, description, "
                "min_x, min_y, max_x, max_y, srs_id) VALUES (?, 'features', ?, ?, ?, ?, ?, ?, ?)",
                (layer, identifier or layer, "cubeseg tree inventory", *bounds, srs_id),
            )
            cur.execute(
                "INSERT INTO gpkg_geometry_columns VALUES (?, 'geom', 'POINT', ?, 1, 0)",
                (layer, srs_id),
            )
            _insert_features(cur, layer, table, columns, (x, y, z), srs_id)
            con.commit()
        finally:
            con.close()


_CORE_TABLES = """
CREATE TABLE gpkg_spatial_ref_sys (
  srs_name TEXT NOT NULL,
  srs_id INTEGER NOT NULL PRIMARY KEY,
  organization TEXT NOT NULL,
  organization_coordsys_id INTEGER NOT NULL,
  definition TEXT NOT NULL,
  description TEXT
);
CREATE TABLE gpkg_contents (
  table_name TEXT NOT NULL PRIMARY KEY,
  data_type TEXT NOT NULL,
  identifier TEXT UNIQUE,
  description TEXT DEFAULT '',
  last_change DATETIME NOT NULL DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ','now')),
  min_x DOUBLE,
  min_y DOUBLE,
  max_x DOUBLE,
  max_y DOUBLE,
  srs_id INTEGER,
  CONSTRAINT fk_gc_r_srs_id FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys(srs_id)
);
CREATE TABLE gpkg_geometry_columns (
  table_name TEXT NOT NULL,
  column_name TEXT NOT NULL,
  geometry_type_name TEXT NOT NULL,
  srs_id INTEGER NOT NULL,
  z TINYINT NOT NULL,
  m TINYINT NOT NULL,
  CONSTRAINT pk_geom_cols PRIMARY KEY (table_name, column_name),
  CONSTRAINT uk_gc_table_name UNIQUE (table_name),
  CONSTRAINT fk_gc_tn FOREIGN KEY (table_name) REFERENCES gpkg_contents(table_name),
  CONSTRAINT fk_gc_srs FOREIGN KEY (srs_id) REFERENCES gpkg_spatial_ref_sys (srs_id)
);
"""
