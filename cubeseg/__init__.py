"""cubeseg: segment coloured terrestrial laser scans by cube-map projection and 2D CNNs."""

from __future__ import annotations

import warnings
from importlib.metadata import PackageNotFoundError, version

from cubeseg.errors import (
    ConfigError,
    CubesegError,
    EmptyScanError,
    FormatError,
    MissingColorError,
    PhotoSetError,
    ScanReadError,
    WeightsUnavailableError,
)

# Snakemake marks directory outputs (our Zarr stores) with a ``.snakemake_timestamp`` file,
# which zarr reports as an unknown member of the store on every open.
warnings.filterwarnings("ignore", message=r"Object at \.snakemake_timestamp is not recognized")

try:
    __version__ = version("cubeseg")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = [
    "__version__",
    "CubesegError",
    "ConfigError",
    "ScanReadError",
    "EmptyScanError",
    "MissingColorError",
    "PhotoSetError",
    "WeightsUnavailableError",
    "FormatError",
]
