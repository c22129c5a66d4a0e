"""Write the labelled scan: every source point and field, plus per-point label columns.

:func:`write_labeled_las` copies a scan to a LAS/LAZ file and appends extra
dimensions (``stem_prob`` float32, ``stem_label`` uint8, ``n_views`` uint8 for
cubeseg). For a LAS/LAZ source the point records are copied byte for byte, in
source order, and the header (version, point format, scales, offsets, global
encoding, ids, dates), VLRs and EVLRs (CRS included) are kept; only the Extra
Bytes VLR grows by the new dimensions. E57/PTX sources become a new LAS 1.4
point format 7 file. Every float dimension cubeseg adds has ``no_data`` NaN in
its Extra Bytes descriptor. A LAZ 1.4 source of point format 6-8 is copied by splicing its
compressed layers (:mod:`cubeseg.io.lazsplice`: the same file, without decompressing and
compressing again the fields that do not change).

With ``las_classes`` (config ``reprojection.las_classes``) the ``classification``
field is rewritten so that GIS tools' class filters see the result: ground 2,
stem :data:`STEM_CLASS` (64, the first user-definable class of point formats
6-10; :data:`STEM_CLASS_LEGACY` 5, high vegetation, in formats 0-5, whose 5-bit
field has no user-definable class), every other point 1 (unclassified); the
source's classification is then kept bit for bit in the extra dimension
``source_classification``, and the classification flags (synthetic, key-point,
withheld, overlap) are left as they were. See ``docs/reprojection.md``.
"""

from __future__ import annotations

import copy
import importlib.util
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import laspy
import lazrs
import numpy as np
from laspy.vlrs.known import ExtraBytesVlr

from cubeseg.errors import ConfigError, FormatError, ScanReadError
from cubeseg.io import lazsplice
from cubeseg.io.files import atomic_output, open_output
from cubeseg.io.formats import GRID_FORMATS, SCAN_SUFFIXES

__all__ = [
    "ENGINES",
    "GRID_SCALE",
    "LAS_CLASSES",
    "NEW_DIMENSIONS",
    "SOURCE_CLASSIFICATION",
    "STEM_CLASS",
    "STEM_CLASS_LEGACY",
    "check_las_classes",
    "class_codes",
    "intensity_to_u16",
    "labeled_dimensions",
    "require_dimensions",
    "write_labeled_las",
]

logger = logging.getLogger(__name__)

#: Valid values of ``engine``.
ENGINES: tuple[str, ...] = ("auto", "laspy", "pdal")

#: The dimensions cubeseg adds, with their dtypes and descriptions (max 31 chars).
NEW_DIMENSIONS: dict[str, tuple[np.dtype, str]] = {
    "stem_prob": (np.dtype(np.float32), "cubeseg stem probability"),
    "stem_label": (np.dtype(np.uint8), "cubeseg 1 stem 0 other"),
    "n_views": (np.dtype(np.uint8), "cubeseg views seeing point"),
    "n_direct": (np.dtype(np.uint8), "cubeseg views labelling directly"),
    "stem_instance": (np.dtype(np.uint32), "cubeseg stem instance, 0 none"),
    "station": (np.dtype(np.uint8), "cubeseg station index"),
}

#: The extra dimension that keeps the source's ``classification`` when cubeseg writes its own.
SOURCE_CLASSIFICATION = "source_classification"
_SOURCE_CLASSIFICATION_DESCRIPTION = "classification before cubeseg"
#: LAS class of ground points (ASPRS "Ground") and of points neither ground nor stem
#: (ASPRS "Unclassified": processed, in no class).
GROUND_CLASS, OTHER_CLASS = 2, 1
#: Default LAS class of stem points in point formats 6-10: the first of the classes
#: 64-255 that the LAS 1.4 specification leaves to users (no ASPRS meaning to clash with).
STEM_CLASS = 64
#: Default LAS class of stem points in point formats 0-5, whose 5-bit classification
#: (0-31) has no user-definable class: ASPRS 5 "High Vegetation", what a stem is.
STEM_CLASS_LEGACY = 5
#: Defaults of ``las_classes`` (config ``reprojection.las_classes``).
LAS_CLASSES: dict[str, Any] = {
    "enabled": True,
    "stem": STEM_CLASS,
    "stem_legacy": STEM_CLASS_LEGACY,
}

_CHUNK = 1_000_000
#: Coordinate scale (m) of LAS files made from E57/PTX sources.
GRID_SCALE = 0.0001


def _lazrs_backends() -> tuple[laspy.LazBackend, ...]:
    backends = [
        b for b in (laspy.LazBackend.LazrsParallel, laspy.LazBackend.Lazrs) if b.is_available()
    ]
    if not backends:
        raise ConfigError(
            "writing LAZ needs the lazrs backend of laspy; install it with "
            "`pip install 'laspy[lazrs]'` (it is a cubeseg dependency)."
        )
    return tuple(backends)


def _las_writer(fh: Any, hdr: laspy.LasHeader, compress: bool) -> laspy.LasWriter:
    """laspy's writer of ``hdr`` on ``fh`` (left open), LAZ through lazrs where ``compress``."""
    return laspy.LasWriter(
        fh,
        hdr,
        do_compress=compress,
        laz_backend=_lazrs_backends() if compress else None,
        closefd=False,
    )


def _check_extra(extra: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for name, arr in extra.items():
        a = np.asarray(arr)
        if a.ndim != 1:
            raise ValueError(f"extra dimension {name!r} has shape {a.shape}; expected (N,)")
        if name in NEW_DIMENSIONS:
            want = NEW_DIMENSIONS[name][0]
            if a.dtype != want:
                raise ValueError(f"extra dimension {name!r} is {a.dtype}; expected {want}")
        if len(name.encode()) > 32:
            raise ValueError(f"extra dimension name {name!r} is longer than LAS's 32 bytes")
        out[name] = a
    lengths = {len(a) for a in out.values()}
    if len(lengths) > 1:
        raise ValueError(f"extra dimensions have different lengths {sorted(lengths)}")
    return out


def _conflicts(source: Any, existing: list[str], names: list[str]) -> None:
    lower = {e.lower(): e for e in existing}
    clash = [f"{lower[n.lower()]!r}" for n in names if n.lower() in lower]
    if clash:
        raise FormatError(
            f"{source} already has dimension(s) {', '.join(clash)}, which cubeseg would add "
            f"({', '.join(names)}); cubeseg does not overwrite a field of yours. Rename or "
            "remove that dimension in a copy of the scan (e.g. with laspy or PDAL) and point "
            "the config at the copy."
        )


def _check_lengths(src: Path, n: int, cols: Mapping[str, np.ndarray]) -> None:
    """FormatError unless every new column has one value per point of the source scan."""
    for name, arr in cols.items():
        if len(arr) != n:
            raise FormatError(
                f"{src} has {n} points but {len(arr)} values of {name!r} were given; "
                "the spherical Parquet and faces store must come from this scan "
                "(re-run the spherical and cubemap rules)."
            )


def check_las_classes(las_classes: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """The ``las_classes`` settings with defaults filled in, or None when they are off.

    ``las_classes`` is config ``reprojection.las_classes``: ``enabled`` (bool), ``stem``
    (the stem class of point formats 6-10, 0-255) and ``stem_legacy`` (that of formats
    0-5, 0-31); neither may be 1 or 2, the classes of other points and of ground.

    >>> check_las_classes({"enabled": True})
    {'enabled': True, 'stem': 64, 'stem_legacy': 5}
    >>> check_las_classes({"enabled": False}) is None
    True
    """
    if las_classes is None:
        return None
    unknown = sorted(set(las_classes) - set(LAS_CLASSES))
    if unknown:
        raise ConfigError(
            f"reprojection.las_classes has unknown key(s) {', '.join(unknown)}; expected "
            f"{', '.join(LAS_CLASSES)}."
        )
    settings = {**LAS_CLASSES, **las_classes}
    if not settings["enabled"]:
        return None
    for key, top in (("stem", 255), ("stem_legacy", 31)):
        code = settings[key]
        if isinstance(code, bool) or not isinstance(code, int | np.integer) or not 0 <= code <= top:
            raise ConfigError(
                f"reprojection.las_classes.{key} is {code!r}; expected an integer class code "
                f"0-{top} (the classification field of point formats "
                f"{'6-10 has 8' if key == 'stem' else '0-5 has 5'} bits)."
            )
        if code in (GROUND_CLASS, OTHER_CLASS):
            raise ConfigError(
                f"reprojection.las_classes.{key} is {code}, the class cubeseg gives "
                f"{'ground' if code == GROUND_CLASS else 'points neither ground nor stem'}; "
                f"choose another (default {LAS_CLASSES[key]})."
            )
        settings[key] = int(code)
    return settings


def class_codes(stem_label: np.ndarray, ground: np.ndarray | None, stem_class: int) -> np.ndarray:
    """The LAS class of every point: ``stem_class`` where ``stem_label`` is 1, else 2
    (ground) where ``ground`` is true, else 1 (unclassified); (N,) uint8.

    A point that is both (a stem's foot that the completion added, or any ground point
    with ``ground.forbid_stem: false``) is stem, as its ``stem_label`` says.

    >>> class_codes(np.array([1, 0, 0, 1]), np.array([0, 1, 0, 1], bool), 64).tolist()
    [64, 2, 1, 64]
    """
    stem = np.asarray(stem_label) != 0
    codes = np.full(stem.shape, OTHER_CLASS, dtype=np.uint8)
    if ground is not None:
        g = np.asarray(ground, dtype=bool)
        if g.shape != stem.shape:
            raise ValueError(f"ground has shape {g.shape}; expected {stem.shape} like stem_label")
        codes[g] = GROUND_CLASS
    codes[stem] = stem_class
    return codes


def _classes(
    las_classes: Mapping[str, Any] | None,
    ground: np.ndarray | None,
    cols: Mapping[str, np.ndarray],
) -> tuple[dict[str, Any] | None, np.ndarray | None]:
    """Checked ``las_classes`` settings (None: off) and the ground flags as bool."""
    settings = check_las_classes(las_classes)
    if settings is None:
        return None, None
    if "stem_label" not in cols:
        raise ValueError("las_classes needs a 'stem_label' column among the extra dimensions")
    if ground is not None:
        ground = np.asarray(ground, dtype=bool)
        if ground.shape != cols["stem_label"].shape:
            raise ValueError(
                f"ground has shape {ground.shape}; expected {cols['stem_label'].shape} "
                "like the extra dimensions"
            )
    return settings, ground


def _engine(engine: str) -> str:
    if engine not in ENGINES:
        raise ConfigError(f"engine is {engine!r}; expected one of {', '.join(ENGINES)}.")
    if engine == "pdal" and importlib.util.find_spec("pdal") is None:
        raise ConfigError(
            "engine 'pdal' needs the `pdal` Python package (python-pdal), which is not "
            "installed; create the conda env workflow/envs/pdal.yaml "
            "(`conda env create -f workflow/envs/pdal.yaml`) or use engine 'auto' (laspy)."
        )
    return "laspy" if engine == "auto" else engine


def write_labeled_las(
    scan_path: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    extra: Mapping[str, np.ndarray],
    *,
    engine: str = "auto",
    scan_index: int | None = None,
    intensity_limits: tuple[float, float] | None = None,
    chunk_size: int = _CHUNK,
    las_classes: Mapping[str, Any] | None = None,
    ground: np.ndarray | None = None,
    splice: bool = True,
) -> None:
    """Copy a scan to LAS/LAZ with extra per-point dimensions appended.

    Parameters
    ----------
    scan_path
        Source scan: LAS/LAZ (copied record by record), E57 or PTX (converted).
    out_path
        Output file; ``.laz`` is compressed (lazrs), ``.las`` is not. Written
        atomically: nothing is left at ``out_path`` on failure.
    extra
        Name -> (N,) array, one value per source point in source order; written
        as LAS extra bytes in the given order with the array's dtype
        (``stem_prob`` must be float32, ``stem_label`` and ``n_views`` uint8,
        ``stem_instance`` uint32).
    engine
        ``"auto"`` (laspy), ``"laspy"`` or ``"pdal"`` (a PDAL pipeline, needs
        the ``pdal`` Python package; LAS/LAZ sources only).
    scan_index
        Which scan of a multi-scan E57/PTX file (see ``cubeseg.io.source.open_scan``).
    intensity_limits
        E57/PTX only: the scan's (min, max) intensity for the uint16 LAS
        intensity (see :func:`intensity_to_u16`); None costs one extra pass
        over the scan to find them.
    chunk_size
        Points per streamed chunk (laspy engine).
    las_classes
        Config ``reprojection.las_classes`` (:func:`check_las_classes`); None or
        ``enabled: false`` leaves ``classification`` as in the source. Enabled, every
        point's ``classification`` becomes :func:`class_codes` of ``extra["stem_label"]``
        and ``ground`` (stem ``stem`` in point formats 6-10, ``stem_legacy`` in 0-5;
        ground 2; others 1), only the class bits are written (the classification flags
        synthetic, key-point, withheld and overlap stay), and a LAS/LAZ source's
        ``classification`` is kept in the extra dimension ``source_classification``
        (uint8, appended after ``extra``; formats 0-5: the 5-bit class 0-31, the flag
        bits staying in place; formats 6-10: the whole 8-bit class). E57/PTX sources
        have no classification to keep.
    ground
        (N,) bool, the ground points (``results/ground/{scan}.parquet``); None: no
        point gets class 2.
    splice
        For a LAZ 1.4 source of point format 6, 7 or 8 in fixed-size chunks and a ``.laz``
        output (laspy engine): copy the compressed layers of the fields that do not
        change and compress only the classification and the new extra bytes
        (:mod:`cubeseg.io.lazsplice`; the same file, written faster). False
        decompresses and compresses every field with laspy.

    Raises
    ------
    FormatError
        The source already has a dimension with one of the new names
        (compared case-insensitively), or its point count differs from the
        arrays' length.
    ScanReadError
        The source cannot be read or is of an unknown type.
    ConfigError
        Unknown engine, ``pdal`` requested but not installed, or bad ``las_classes``.

    Notes
    -----
    The laspy engine streams ``chunk_size`` points at a time: memory is about
    ``chunk_size * 3 * record_size`` bytes (source chunk, output chunk,
    compressor buffers; ~150 MB for 1 M points of 40 bytes) besides the
    ``extra`` arrays themselves (6 bytes per point for cubeseg's three), and with
    ``las_classes`` one byte per point for the class codes. The
    PDAL engine loads the whole cloud (PDAL's standard mode; ``filters.python``
    is not streamable): about 2-3 times the uncompressed size of the cloud.
    """
    src = Path(scan_path)
    cols = _check_extra(extra)
    chosen = _engine(engine)
    classes, ground = _classes(las_classes, ground, cols)
    suffix = src.suffix.lower()
    if SCAN_SUFFIXES.get(suffix) == "las":
        if chosen == "pdal":
            from cubeseg.io.laspdal import _write_pdal

            _write_pdal(src, Path(out_path), cols, classes, ground)
        else:
            _write_from_las(src, Path(out_path), cols, chunk_size, classes, ground, splice)
    elif SCAN_SUFFIXES.get(suffix) in GRID_FORMATS:
        if chosen == "pdal":
            raise ConfigError(
                f"{src}: engine 'pdal' handles LAS/LAZ sources only; use engine 'auto' for "
                f"{suffix} scans."
            )
        _write_from_grid(
            src, Path(out_path), cols, scan_index, intensity_limits, chunk_size, classes, ground
        )
    else:
        raise ScanReadError(
            f"{src}: unknown scan type {suffix!r}; expected one of {', '.join(SCAN_SUFFIXES)}."
        )


# --------------------------------------------------------------------------- LAS/LAZ, laspy


def _labelled_header(hdr: laspy.LasHeader, cols: Mapping[str, np.ndarray]) -> laspy.LasHeader:
    """The source header with the new extra dimensions; other VLRs untouched and in place."""
    new = copy.deepcopy(hdr)
    old_eb = hdr.vlrs.get("ExtraBytesVlr")
    pos = next((i for i, v in enumerate(hdr.vlrs) if isinstance(v, ExtraBytesVlr)), None)
    params = [_params(name, arr.dtype) for name, arr in cols.items()]
    new.add_extra_dims(params)  # re-creates the Extra Bytes VLR at the end of the list
    auto = new.vlrs.extract("ExtraBytesVlr")[0]
    eb = ExtraBytesVlr()
    kept = list(copy.deepcopy(old_eb[0]).extra_bytes_structs) if old_eb else []
    # laspy's regenerated structs for the source's own dims are replaced by the source's
    # original structs (byte-identical, with their options/no_data fields); dims the source
    # left unregistered (laspy's "ExtraBytes") keep laspy's undocumented-bytes struct.
    eb.extra_bytes_structs = kept + list(auto.extra_bytes_structs[len(kept) :])
    if pos is None:
        new.vlrs.append(eb)
    else:
        new.vlrs.insert(pos, eb)
    return new


def _params(name: str, dtype: np.dtype, description: str | None = None) -> laspy.ExtraBytesParams:
    """The Extra Bytes description of a dimension cubeseg adds: float ones get no_data NaN
    (their missing values, e.g. ``stem_prob`` of a point no view saw)."""
    if description is None:
        description = NEW_DIMENSIONS[name][1] if name in NEW_DIMENSIONS else ""
        if name == SOURCE_CLASSIFICATION:
            description = _SOURCE_CLASSIFICATION_DESCRIPTION
    no_data = [np.nan] if np.dtype(dtype).kind == "f" else None
    return laspy.ExtraBytesParams(name=name, type=dtype, description=description, no_data=no_data)


def _final_structs(hdr: laspy.LasHeader, cols: Mapping[str, np.ndarray]) -> list[Any]:
    """The Extra Bytes structs of ``hdr`` with min/max of the new (last) dims from ``cols``."""
    structs = copy.deepcopy(list(hdr.vlrs.get("ExtraBytesVlr")[0].extra_bytes_structs))
    for struct, arr in zip(structs[len(structs) - len(cols) :], cols.values(), strict=True):
        _set_stats(struct, arr)
    return structs


def _set_stats(struct: Any, arr: np.ndarray) -> None:
    """Write exact min/max of ``arr`` into an Extra Bytes struct (cleared when all NaN/empty)."""
    mask = struct.MIN_BIT_MASK | struct.MAX_BIT_MASK
    if arr.size == 0:
        struct.options &= ~mask
        return
    if arr.dtype.kind == "f":  # fmin/fmax skip NaN without a copy; infinities need one
        lo, hi = np.fmin.reduce(arr), np.fmax.reduce(arr)
        if not (np.isfinite(lo) and np.isfinite(hi)):
            finite = arr[np.isfinite(arr)]
            if finite.size == 0:
                struct.options &= ~mask
                return
            lo, hi = finite.min(), finite.max()
    else:
        lo, hi = arr.min(), arr.max()
    long_type = struct._long_type()
    np.frombuffer(struct._min, dtype=long_type)[:1] = np.asarray(lo).astype(long_type)
    np.frombuffer(struct._max, dtype=long_type)[:1] = np.asarray(hi).astype(long_type)
    struct.options |= mask


def _drop_copc(src: Path, hdr: laspy.LasHeader, evlrs: Any) -> Any:
    """Remove COPC's info VLR and hierarchy EVLR: the copy is a plain LAZ, not a valid COPC."""
    is_copc = [v for v in hdr.vlrs if getattr(v, "user_id", "") == "copc"]
    if not is_copc:
        return evlrs
    logger.warning(
        "%s is a COPC file: its COPC info VLR and hierarchy EVLR are dropped, the labelled copy "
        "is a plain LAZ in the same point order (re-index it with PDAL writers.copc if needed)",
        src,
    )
    for v in is_copc:
        hdr.vlrs.remove(v)
    return type(evlrs)([v for v in evlrs if getattr(v, "user_id", "") != "copc"])


def _record_prefix(old: np.dtype, new: np.dtype) -> int:
    """The size of ``old`` when its records are the first bytes of ``new``'s (every field at
    the same offset with the same type, no gap), else 0 (copy field by field)."""
    fields = old.fields or {}
    new_fields = new.fields or {}
    end = 0
    for name, (dt, off, *_) in sorted(fields.items(), key=lambda f: f[1][1]):
        if off != end or name not in new_fields or new_fields[name][:2] != (dt, off):
            return 0
        end = off + dt.itemsize
    return int(end) if fields and end == old.itemsize <= new.itemsize else 0


def _stem_class(classes: Mapping[str, Any], point_format_id: int) -> int:
    """The stem class for a point format: ``stem`` in formats 6-10, ``stem_legacy`` in 0-5."""
    return int(classes["stem"] if point_format_id >= 6 else classes["stem_legacy"])


def _write_from_las(
    src: Path,
    out: Path,
    cols: Mapping[str, np.ndarray],
    chunk_size: int,
    classes: Mapping[str, Any] | None = None,
    ground: np.ndarray | None = None,
    splice: bool = True,
) -> None:
    try:
        reader = laspy.open(str(src))
    except Exception as exc:
        raise ScanReadError(f"{src}: cannot read the LAS/LAZ scan ({exc}).") from exc
    with reader:
        hdr = reader.header
        n = int(hdr.point_count)
        added = list(cols) + ([SOURCE_CLASSIFICATION] if classes else [])
        _conflicts(src, list(hdr.point_format.dimension_names), added)
        _check_lengths(src, n, cols)
        codes = None
        header_cols: dict[str, np.ndarray] = dict(cols)
        if classes:
            codes = class_codes(
                cols["stem_label"], ground, _stem_class(classes, hdr.point_format.id)
            )
            header_cols[SOURCE_CLASSIFICATION] = np.zeros(0, dtype=np.uint8)
        evlrs = hdr.evlrs if hdr.evlrs is not None else []
        if len(evlrs) and hdr.version.minor < 4:
            raise ScanReadError(
                f"{src}: LAS {hdr.version} with EVLRs (waveform data) is not supported; "
                "convert it to LAS 1.4 first (e.g. `pdal translate` with minor_version=4)."
            )
        new_hdr = _labelled_header(hdr, header_cols)
        evlrs = _drop_copc(src, new_hdr, evlrs)
        compress = out.suffix.lower() == ".laz"
        the_plan = lazsplice.plan(hdr, new_hdr) if compress and splice else None
        with atomic_output(out) as tmp:
            try:
                with open_output(tmp) as fh:  # a write error comes out as OSError
                    if the_plan is not None:
                        try:
                            _write_spliced(fh, src, hdr, new_hdr, the_plan, cols, codes, evlrs)
                        except lazsplice.Unspliceable as exc:
                            logger.warning("%s; every field is compressed again instead", exc)
                            fh.seek(0)
                            fh.truncate()
                            the_plan = None
                    if the_plan is None:
                        _write_records(
                            fh, src, reader, new_hdr, cols, codes, chunk_size, compress, evlrs
                        )
            except lazrs.LazrsError as exc:  # reading the source's compressed points failed
                raise ScanReadError(
                    f"{src}: cannot decompress the LAZ scan's points ({exc}); the file is "
                    "truncated or corrupt. Copy it again from the scanner's export, or check "
                    "it with `lasinfo` or `pdal info`."
                ) from exc
    logger.info("wrote %s: %d points, added %s", out, n, ", ".join(added))
    if codes is not None:
        _log_classes(out, codes)


def _write_spliced(
    fh: Any,
    src: Path,
    hdr: laspy.LasHeader,
    new_hdr: laspy.LasHeader,
    the_plan: lazsplice.Plan,
    cols: Mapping[str, np.ndarray],
    codes: np.ndarray | None,
    evlrs: Any,
) -> tuple[int, int] | None:
    """The labelled LAZ by :mod:`cubeseg.io.lazsplice`; returns the source classes' range."""
    written, kept = lazsplice.write(
        fh, src, hdr, new_hdr, the_plan, dict(cols), codes,
        SOURCE_CLASSIFICATION if codes is not None else None,
    )  # fmt: skip
    if len(evlrs):
        written.number_of_evlrs = len(evlrs)
        written.start_of_first_evlr = fh.tell()
        evlrs.write_to(fh, as_extended=True)
    written.vlrs.get("ExtraBytesVlr")[0].extra_bytes_structs = _final_structs(
        new_hdr, _stats_cols(cols, codes, kept)
    )
    fh.seek(0)
    written.write_to(fh, ensure_same_size=True)
    return kept


def _stats_cols(
    cols: Mapping[str, np.ndarray], codes: np.ndarray | None, kept: tuple[int, int] | None
) -> dict[str, np.ndarray]:
    """The arrays whose min/max the new Extra Bytes descriptors get."""
    stats = dict(cols)
    if codes is not None:
        stats[SOURCE_CLASSIFICATION] = np.array(kept if kept else [], dtype=np.uint8)
    return stats


def _write_records(
    fh: Any,
    src: Path,
    reader: Any,
    new_hdr: laspy.LasHeader,
    cols: Mapping[str, np.ndarray],
    codes: np.ndarray | None,
    chunk_size: int,
    compress: bool,
    evlrs: Any,
) -> tuple[int, int] | None:
    """The labelled LAS/LAZ by laspy, record by record; returns the source classes' range."""
    hdr = reader.header
    n = int(hdr.point_count)
    kept_lo, kept_hi = 255, -1
    old_names = list(hdr.point_format.dtype().names)
    writer = _las_writer(fh, new_hdr, compress)
    done = 0
    prefix = _record_prefix(hdr.point_format.dtype(), new_hdr.point_format.dtype())
    # one record buffer for every chunk (every field is set anew in each)
    buffer = laspy.PackedPointRecord.zeros(min(int(chunk_size), n), new_hdr.point_format)
    for chunk in reader.chunk_iterator(int(chunk_size)):
        m = len(chunk)
        rec = laspy.PackedPointRecord(buffer.array[:m], new_hdr.point_format)
        if prefix:  # the source record is the new one's first bytes: one copy
            out_bytes = rec.array.view(np.uint8).reshape(m, -1)
            out_bytes[:, :prefix] = chunk.array.view(np.uint8).reshape(m, -1)
        else:
            for name in old_names:
                rec.array[name] = chunk.array[name]
        for name, arr in cols.items():
            rec.array[name] = arr[done : done + m]
        if codes is not None:  # the class bits only: the flags stay as they were
            kept = np.asarray(chunk["classification"], dtype=np.uint8)
            rec.array[SOURCE_CLASSIFICATION] = kept
            if m:
                kept_lo, kept_hi = min(kept_lo, int(kept.min())), max(kept_hi, int(kept.max()))
            rec["classification"] = codes[done : done + m]
        writer.write_points(rec)
        done += m
    if done != n:
        raise ScanReadError(
            f"{src}: header says {n} points but {done} could be read; the file is "
            "truncated or corrupt."
        )
    if len(evlrs):
        writer.write_evlrs(evlrs)
    range_ = (kept_lo, kept_hi) if codes is not None and kept_hi >= 0 else None
    # laspy recomputes extra-bytes min/max while writing (and not reliably): put
    # back the source's own structs verbatim and exact statistics for the new dims.
    writer.header.vlrs.get("ExtraBytesVlr")[0].extra_bytes_structs = _final_structs(
        new_hdr, _stats_cols(cols, codes, range_)
    )
    writer.close()
    return range_


def _log_classes(out: Path, codes: np.ndarray) -> None:
    # in blocks: bincount casts to intp, 8 bytes of fresh memory per point at once
    counts = np.zeros(256, dtype=np.int64)
    for s in range(0, codes.size, 1 << 20):
        counts += np.bincount(codes[s : s + (1 << 20)], minlength=256)
    values = np.flatnonzero(counts)
    counts = counts[values]
    logger.info(
        "%s: LAS classes %s",
        out,
        ", ".join(f"{int(v)}: {int(c)} points" for v, c in zip(values, counts, strict=True)),
    )


# --------------------------------------------------------------------------- E57 / PTX


def _open_grid(src: Path, scan_index: int | None, chunk_size: int) -> tuple[Any, bool]:
    """Open an E57/PTX scan with its own colour when it has one; (source, has_colour)."""
    from cubeseg.errors import MissingColorError
    from cubeseg.io.source import open_scan

    # every point is kept: damaged ones (the spherical stage stopped on them, or marked them
    # invalid as asked) are written with valid = 0, never refused here
    kw: dict[str, Any] = {
        "scan_index": scan_index,
        "chunk_size": chunk_size,
        "bad_points": "invalid",
    }
    try:
        return open_scan(src, color="rgb", **kw), True
    except MissingColorError:
        return open_scan(src, color="intensity", **kw), False


def _intensity_limits(src: Path, scan_index: int | None, chunk_size: int) -> tuple[float, float]:
    """Finite min and max of a scan's intensity (one extra pass over the scan)."""
    scan, _ = _open_grid(src, scan_index, chunk_size)
    lo, hi = np.inf, -np.inf
    for ch in scan.chunks():
        v = np.asarray(ch["intensity"], dtype=np.float64)
        v = v[np.isfinite(v)]
        if v.size:
            lo, hi = min(lo, float(v.min())), max(hi, float(v.max()))
    return (lo, hi) if lo <= hi else (0.0, 1.0)


def intensity_to_u16(values: np.ndarray, limits: tuple[float, float]) -> np.ndarray:
    """Map float intensity to LAS uint16.

    When ``limits`` (the scan's min and max) lie within [0, 1] (normalised
    intensity, as PTX and most E57 files store it) the value is
    ``rint(i * 65535)``; otherwise ``[lo, hi]`` is mapped linearly onto
    ``[0, 65535]``. Clipped to the uint16 range; NaN -> 0.
    """
    lo, hi = float(limits[0]), float(limits[1])
    v = np.asarray(values, dtype=np.float64)
    if lo >= 0.0 and hi <= 1.0:
        scaled = v * 65535.0
    else:
        scaled = (v - lo) * (65535.0 / (hi - lo)) if hi > lo else np.zeros_like(v)
    scaled = np.nan_to_num(scaled, nan=0.0, posinf=65535.0, neginf=0.0)
    return np.clip(np.rint(scaled), 0, 65535).astype(np.uint16)


def _write_from_grid(
    src: Path,
    out: Path,
    cols: Mapping[str, np.ndarray],
    scan_index: int | None,
    intensity_limits: tuple[float, float] | None,
    chunk_size: int,
    classes: Mapping[str, Any] | None = None,
    ground: np.ndarray | None = None,
) -> None:
    """E57/PTX -> LAS 1.4 point format 7 in file coordinates at 0.1 mm."""
    scan, has_colour = _open_grid(src, scan_index, chunk_size)
    fields = set(scan.fields)
    n_src = int(scan.n_points)
    grid = [k for k in ("row_index", "column_index") if k in fields]
    has_int = "intensity" in fields
    own = [*grid, "valid"] + (["source_intensity"] if has_int else [])
    _conflicts(src, own, list(cols))
    _check_lengths(src, n_src, cols)
    codes = None
    if classes:  # format 7; the source has no classification to keep
        codes = class_codes(cols["stem_label"], ground, _stem_class(classes, 7))
    if has_int and intensity_limits is None:
        intensity_limits = _intensity_limits(src, scan_index, chunk_size)
    params = [_params(k, np.dtype(np.int32), "scanner grid") for k in grid]
    params.append(_params("valid", np.dtype(np.uint8), "1 = a return"))
    if has_int:
        params.append(_params("source_intensity", np.dtype(np.float32), "intensity as in the file"))
    params += [_params(k, a.dtype) for k, a in cols.items()]
    compress = out.suffix.lower() == ".laz"
    writer: laspy.LasWriter | None = None
    hdr: laspy.LasHeader | None = None
    done = 0
    with atomic_output(out) as tmp, open_output(tmp) as fh:
        for ch in scan.chunks(frame="file"):
            xyz = np.column_stack([np.asarray(ch[c], dtype=np.float64) for c in ("x", "y", "z")])
            m = len(xyz)
            if done + m > n_src:
                raise ScanReadError(f"{src}: more points than the {n_src} the header announces.")
            if writer is None:
                hdr = laspy.LasHeader(version="1.4", point_format=7)
                hdr.scales = np.full(3, GRID_SCALE)
                fin = np.isfinite(xyz).all(axis=1)
                hdr.offsets = np.floor(xyz[fin].min(axis=0)) if fin.any() else np.zeros(3)
                hdr.add_extra_dims(params)
                writer = _las_writer(fh, hdr, compress)
            assert hdr is not None
            bad = ~np.isfinite(xyz).all(axis=1)
            xyz[bad] = hdr.offsets  # LAS cannot hold NaN; such points have valid = 0
            rec = laspy.ScaleAwarePointRecord.zeros(m, header=hdr)
            rec.x, rec.y, rec.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
            if has_colour:
                for c in ("red", "green", "blue"):
                    rec[c] = np.asarray(ch[c], dtype=np.uint16) * np.uint16(257)
            if has_int:
                inten = np.asarray(ch["intensity"], dtype=np.float32)
                assert intensity_limits is not None
                rec["intensity"] = intensity_to_u16(inten, intensity_limits)
                rec["source_intensity"] = inten
            for k in grid:
                rec[k] = np.asarray(ch[k], dtype=np.int32)
            rec["valid"] = (np.asarray(ch["valid"], dtype=bool) & ~bad).astype(np.uint8)
            for k, a in cols.items():
                rec[k] = a[done : done + m]
            if codes is not None:
                rec["classification"] = codes[done : done + m]
            writer.write_points(rec)
            done += m
        if writer is None:
            raise ScanReadError(f"{src}: the scan yielded no points.")
        if done != n_src:
            raise ScanReadError(
                f"{src}: read {done} points but the header announces {n_src}; the file is "
                "truncated or corrupt."
            )
        writer.header.vlrs.get("ExtraBytesVlr")[0].extra_bytes_structs = _final_structs(hdr, cols)
        writer.close()
    logger.info("wrote %s from %s: %d points", out, src.name, done)
    if codes is not None:
        _log_classes(out, codes)


# --------------------------------------------------------------------------- reading it back


def labeled_dimensions(path: str | os.PathLike[str]) -> set[str]:
    """The dimension names of a labelled LAS/LAZ (header only); ScanReadError if unreadable."""
    try:
        with laspy.open(path) as reader:
            return set(reader.header.point_format.dimension_names)
    except FileNotFoundError as exc:
        raise ScanReadError(
            f"{path}: labelled scan not found; expected the LAZ written by the reproject rule "
            "(results/labeled/{dataset}/{scan}.laz). Run the workflow up to reproject first."
        ) from exc
    except (laspy.errors.LaspyException, ValueError) as exc:
        raise ScanReadError(
            f"{path}: cannot read the labelled scan ({exc}); expected a LAS/LAZ file. "
            "Delete it and rerun the reproject rule."
        ) from exc


def require_dimensions(path: str | os.PathLike[str], names: tuple[str, ...]) -> set[str]:
    """:func:`labeled_dimensions`, checked to include ``names``; FormatError otherwise."""
    have = labeled_dimensions(path)
    missing = [d for d in names if d not in have]
    if missing:
        from cubeseg.io.stores import invalid

        raise invalid(
            "labeled", path,
            f"dimension(s) {', '.join(missing)} missing (gt_label is the ground truth, "
            "stem_label the prediction; a scan without ground truth cannot be scored)",
        )  # fmt: skip
    return have
