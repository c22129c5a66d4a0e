"""cubeseg: segment coloured terrestrial laser scans by cube-map projection and 2D CNNs."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from cubeseg.errors import *  # noqa: F403 - the errors, importable from cubeseg
from cubeseg.errors import __all__ as _errors

try:
    __version__ = version("cubeseg")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__", *_errors]
