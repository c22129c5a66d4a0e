"""The one table of scan file formats: which suffix is read by which reader module.

Everything that needs to know whether a path is a scan file, and of which format, asks
this module (the config check, the readers, the labelled-LAZ writer); it imports no
reader, so that the config check stays fast.
"""

from __future__ import annotations

from pathlib import Path

from cubeseg.errors import ScanReadError

__all__ = [
    "GRID_FORMATS",
    "LAS_SUFFIXES",
    "SCAN_SUFFIXES",
    "format_of",
]

#: Scan file suffixes (lower case) and the format of each; the format names the reader
#: module (``cubeseg.io.las``, ``cubeseg.io.e57``, ``cubeseg.io.ptx``).
SCAN_SUFFIXES: dict[str, str] = {".las": "las", ".laz": "las", ".e57": "e57", ".ptx": "ptx"}
#: Suffixes of the LAS format (LAS and its compressed form LAZ).
LAS_SUFFIXES: tuple[str, ...] = tuple(s for s, f in SCAN_SUFFIXES.items() if f == "las")
#: Formats of structured scans (a row/column grid, possibly several scans per file).
GRID_FORMATS: frozenset[str] = frozenset({"e57", "ptx"})


def format_of(path: str | Path) -> str:
    """The format of a scan file, from its suffix; ScanReadError for an unknown suffix."""
    path = Path(path)
    fmt = SCAN_SUFFIXES.get(path.suffix.lower())
    if fmt is None:
        raise ScanReadError(
            f"{path}: unknown scan file extension {path.suffix!r}; supported extensions are "
            f"{', '.join(sorted(SCAN_SUFFIXES))} (LAS/LAZ, E57, Leica PTX). Convert the "
            "scan to one of these formats."
        )
    return fmt
