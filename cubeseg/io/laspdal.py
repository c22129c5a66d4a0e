"""The ``pdal`` engine of :func:`cubeseg.io.lasout.write_labeled_las`: readers.las ->
filters.python (adds the dimensions, sets the classes) -> writers.las."""

from __future__ import annotations

import json
import logging
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import laspy
import numpy as np

from cubeseg.errors import ConfigError, FormatError, ScanReadError
from cubeseg.io.files import atomic_output
from cubeseg.io.lasout import (
    SOURCE_CLASSIFICATION,
    _conflicts,
    _log_classes,
    _stem_class,
    class_codes,
)

logger = logging.getLogger("cubeseg.io.lasout")


_PDAL_SCRIPT = """
import numpy as np

def add_dims(ins, outs):
    data = np.load(pdalargs["npz"])
    n = len(ins["X"])
    if "Classification" in data.files:  # cubeseg's LAS classes: keep the source's first
        outs["source_classification"] = ins["Classification"].astype(np.uint8)
    for name in data.files:
        if len(data[name]) != n:
            raise RuntimeError(f"{name}: {len(data[name])} values for {n} points")
        outs[name] = data[name]
    return True
"""

_PDAL_TYPES = {
    "float32": "float",
    "float64": "double",
    "uint8": "uint8",
    "int8": "int8",
    "uint16": "uint16",
    "int16": "int16",
    "uint32": "uint32",
    "int32": "int32",
    "uint64": "uint64",
    "int64": "int64",
}


def _write_pdal(
    src: Path,
    out: Path,
    cols: Mapping[str, np.ndarray],
    classes: Mapping[str, Any] | None = None,
    ground: np.ndarray | None = None,
) -> None:
    """readers.las -> filters.python (adds the dims, sets the classes) -> writers.las
    forward=all. PDAL writes its own Extra Bytes descriptors (no ``no_data``)."""
    import pdal  # checked importable by _engine

    with laspy.open(str(src)) as reader:
        n = int(reader.header.point_count)
        fmt = int(reader.header.point_format.id)
        added = list(cols) + ([SOURCE_CLASSIFICATION] if classes else [])
        _conflicts(src, list(reader.header.point_format.dimension_names), added)
    for name, arr in cols.items():
        if len(arr) != n:
            raise FormatError(f"{src} has {n} points but {len(arr)} values of {name!r} given")
    arrays = dict(cols)
    dims = [f"{k}={_PDAL_TYPES[str(a.dtype)]}" for k, a in cols.items()]
    if classes:  # PDAL's Classification holds the class bits only; its flags are dimensions
        arrays["Classification"] = class_codes(
            cols["stem_label"], ground, _stem_class(classes, fmt)
        )
        dims.append(f"{SOURCE_CLASSIFICATION}=uint8")
    with tempfile.TemporaryDirectory(prefix="cubeseg-pdal-") as tdir:
        npz = Path(tdir) / "extra.npz"
        np.savez(npz, **arrays)
        with atomic_output(out) as tmp:
            stages = [
                {"type": "readers.las", "filename": str(src)},
                {
                    "type": "filters.python",
                    "source": _PDAL_SCRIPT,
                    "function": "add_dims",
                    "module": "cubeseg_add_dims",
                    "pdalargs": json.dumps({"npz": str(npz)}),
                    "add_dimension": dims,
                },
                {
                    "type": "writers.las",
                    "filename": str(tmp),
                    "forward": "all",
                    "extra_dims": "all",
                    "compression": "laszip" if out.suffix.lower() == ".laz" else "none",
                },
            ]
            try:
                pipeline = pdal.Pipeline(json.dumps({"pipeline": stages}))
                count = pipeline.execute()
            except RuntimeError as exc:
                if "filters.python" in str(exc):
                    raise ConfigError(
                        "engine 'pdal' needs PDAL's filters.python stage, which this PDAL cannot "
                        f"load ({exc}); install the PDAL Python plugins (conda-forge or PyPI "
                        "package pdal-plugins) or use engine 'auto' (laspy)."
                    ) from exc
                raise ScanReadError(f"{src}: the PDAL pipeline failed: {exc}") from exc
            if count != n:
                raise ScanReadError(f"{src}: PDAL wrote {count} points, expected {n}")
    logger.info("wrote %s with PDAL: %d points, added %s", out, n, ", ".join(added))
    if classes:
        _log_classes(out, arrays["Classification"])
