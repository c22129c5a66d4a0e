"""Exceptions raised by cubeseg.

One root exception, :class:`CubesegError`, with specific subclasses that also
inherit a builtin, so callers can catch either (``except OSError`` keeps
working for unreadable files, ``except ValueError`` for bad values).
Every message names the file or setting concerned, what was found, what was
expected and how to fix it.
"""

from __future__ import annotations

__all__ = [
    "CubesegError",
    "ConfigError",
    "ScanReadError",
    "EmptyScanError",
    "MissingColorError",
    "PhotoSetError",
    "WeightsUnavailableError",
    "FormatError",
    "OutputWriteError",
    "ViewpointError",
]


class CubesegError(Exception):
    """Root of every error cubeseg raises on purpose."""


class ConfigError(CubesegError, ValueError):
    """A configuration value is missing, of the wrong type, or out of range."""


class ScanReadError(CubesegError, OSError):
    """A scan file cannot be read: unknown format, corrupt or truncated."""


class EmptyScanError(CubesegError, ValueError):
    """A scan holds no points, or no valid point at all."""


class MissingColorError(CubesegError, ValueError):
    """A scan has no colour and its config entry did not ask for ``color: intensity``, or
    its colour source holds one value for every point (no information)."""


class PhotoSetError(CubesegError, ValueError):
    """A photo set is malformed: missing mask, size mismatch, unreadable image."""


class WeightsUnavailableError(CubesegError, RuntimeError):
    """Pretrained encoder weights are requested but cannot be had offline."""


class FormatError(CubesegError, ValueError):
    """An intermediate file (Parquet, Zarr, checkpoint) does not have the expected schema."""


class ViewpointError(CubesegError, ValueError):
    """No virtual station can be placed in a merged cloud as asked: the cloud is too sparse
    for any, or has fewer free, well covered cells than the viewpoints asked for."""


class OutputWriteError(CubesegError, OSError):
    """An output cannot be written: the disk is full, the folder is read-only, an I/O error.

    ``errno`` and ``filename`` are those of the failure (``errno.ENOSPC`` for a full disk)
    and the output path.
    """

    def __str__(self) -> str:  # OSError's own would print "[Errno 28] None: path"
        return str(self.args[0]) if self.args else super().__str__()
