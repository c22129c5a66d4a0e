"""Cube-map projection of a spherical scan (paper Eq. 4-7 and section 2.1.3).

A scan in the spherical Parquet contract (``results/spherical/{scan}.parquet``) is
projected onto the faces of a cube centred on the scanner, one cube per yaw offset
("view"). Each face is rendered as the image a 90 degree pinhole camera at the scanner
looking along the face axis would see, keeping the *nearest* point of every pixel. The
result is the Faces Zarr v3 store (``results/faces/{scan}.zarr``) plus PNG previews.

Face geometry (see ``docs/projection.md``)
------------------------------------------
For a view with yaw offset ``a`` the points are first rotated by ``-a`` about z, so the
``px`` face of that view looks along azimuth ``a``. The face of a point is the axis of the
largest absolute component, ties broken x before y before z (the first maximum), and the
sign picks ``p``/``n``. With ``m`` that largest absolute component (Eq. 4) and the camera
basis (forward, right, up) of the face, the normalised plane coordinates are
``u = (p . right) / m`` and ``v = (p . up) / m`` (Eq. 5-7), both in [-1, 1], and the pixel is
``col = floor((u + 1) / 2 * S)``, ``row = floor((1 - v) / 2 * S)`` clamped to ``[0, S - 1]``
(u = +1 / v = -1 exactly fall in the last column / row).

=====  =========  =========  =========
face   forward    right      up
=====  =========  =========  =========
px     +x         -y         +z
nx     -x         +y         +z
py     +y         +x         +z
ny     -y         -x         +z
pz     +z         +y         +x
nz     -z         -y         +x
=====  =========  =========  =========

In every basis ``right = forward x up``, i.e. ``right x up = -forward``: the images are
upright and not mirrored (a real camera, not a view from behind the cube face).
"""

from __future__ import annotations

import collections
import contextlib
import functools
import importlib
import json
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cubeseg.errors import ConfigError, EmptyScanError
from cubeseg.io.files import atomic_output
from cubeseg.io.stores import FacesWriter, SphericalFile, create_faces, invalid, open_spherical
from cubeseg.progress import Progress
from cubeseg.projection.raster import (
    DEFAULT_FACES,
    FACE_BASES,
    FACE_NAMES,
    PANORAMA_TILES,
    FaceRaster,
    _check_faces,
    _check_size,
    project_to_faces,
    project_to_panorama,
    rasterize_nearest,
)

__all__ = [
    "FACE_NAMES",
    "FACE_BASES",
    "DEFAULT_FACES",
    "PANORAMA_TILES",
    "project_to_faces",
    "project_to_panorama",
    "rasterize_nearest",
    "FaceRaster",
    "write_faces",
]

logger = logging.getLogger(__name__)

_REQUIRED_COLUMNS = ("x", "y", "z", "range", "valid", "red", "green", "blue")
_POINT_CHUNK = 1_000_000
#: Full scale of LAS intensity (uint16; the LAS 1.4 specification asks writers to scale
#: the sensor's range to all 16 bits), the divisor of the ``las_uint16`` rule.
_LAS_INTENSITY_MAX = 65535.0


# --------------------------------------------------------------------------------------
# Parquet -> Zarr stage
# --------------------------------------------------------------------------------------


def _result(future: Any, path: Path) -> Any:
    """The next batch from the reader thread; read errors become :class:`FormatError`."""
    import pyarrow as pa

    try:
        return future.result()
    except (OSError, pa.ArrowException) as exc:
        raise invalid(
            "spherical", path, f"reading failed ({exc}); it is corrupt or truncated"
        ) from exc


def _preview_images(
    rgb: np.ndarray,
    gt: np.ndarray | None,
    faces: tuple[str, ...],
    view: int,
    out: Path,
    pool: Any,
) -> tuple[list[Any], list[Any]]:
    """Queue the PNGs of one view on ``pool`` (zlib releases the GIL); return the tiles."""
    from PIL import Image

    tiles = []
    jobs = []
    for f, name in enumerate(faces):
        img = Image.fromarray(rgb[f])
        jobs.append(pool.submit(img.save, out / f"v{view}_{name}.png", compress_level=1))
        tiles.append(img)
        if gt is not None:
            over = (rgb[f] * 0.6).astype(np.uint8)
            over[gt[f] == 1] = (255, 40, 40)
            jobs.append(
                pool.submit(
                    Image.fromarray(over).save, out / f"v{view}_{name}_gt.png", compress_level=1
                )
            )
    return tiles, jobs


def _overview(rows: list[list[Any]], faces: tuple[str, ...], yaws: list[float], path: Path) -> None:
    from PIL import Image, ImageDraw

    size = rows[0][0].size[0]
    tile = min(size, 256)
    pad = 4
    label_h = 14
    w = len(faces) * (tile + pad) + pad
    h = len(rows) * (tile + label_h + pad) + pad
    sheet = Image.new("RGB", (w, h), (40, 40, 40))
    draw = ImageDraw.Draw(sheet)
    for v, row in enumerate(rows):
        y0 = pad + v * (tile + label_h + pad)
        for f, img in enumerate(row):
            x0 = pad + f * (tile + pad)
            draw.text((x0 + 2, y0), f"view {v} (yaw {yaws[v]:g}) {faces[f]}", fill=(230, 230, 230))
            small = img if tile == size else img.resize((tile, tile), Image.Resampling.BOX)
            sheet.paste(small, (x0, y0 + label_h))
    sheet.save(path, compress_level=1)


@dataclass(frozen=True)
class FacesJob:
    """The checked settings of one :func:`write_faces` call."""

    faces: tuple[str, ...]
    size: int
    yaws: list[float]
    chunk_size: int
    projection: str


def _check_job(
    face_size: int, faces: Sequence[str], yaw_offsets_deg: Sequence[float], chunk_size: int,
    projection: str,
) -> FacesJob:  # fmt: skip
    if projection not in ("cube", "panorama"):
        raise ConfigError(f"projection {projection!r}: expected 'cube' or 'panorama'")
    names = PANORAMA_TILES if projection == "panorama" else _check_faces(faces)
    size = _check_size(face_size)
    yaws = [float(a) for a in np.atleast_1d(np.asarray(yaw_offsets_deg, dtype=np.float64))]
    if not yaws or not all(math.isfinite(a) for a in yaws):
        raise ConfigError(
            f"projection.yaw_offsets_deg is {list(yaw_offsets_deg)}; expected a non-empty list "
            "of finite angles in degrees, e.g. [0, 45]"
        )
    if int(chunk_size) < 1:
        raise ConfigError(f"chunk_size is {chunk_size}; expected a positive integer")
    return FacesJob(names, size, yaws, int(chunk_size), projection)


@dataclass
class _PointPass:
    """What the pass over the points leaves: one raster per view and the counts."""

    rasters: list[FaceRaster]
    on_faces: list[int]
    n_valid: int
    n_read: int
    clock: dict[str, float]


def _point_pass(
    job: FacesJob, sph: SphericalFile, has_gt: bool, store: Any, pools: tuple[Any, Any]
) -> _PointPass:
    """Project and rasterise every batch of points; queue their face and pixel for storing.

    Pipeline on 2 threads besides the main one: the reader (``pools[0]``) prefetches the
    next batch and the writer (``pools[1]``) compresses and stores the per-point arrays of
    the previous one while the (GIL-free) compiled kernels project and rasterise the
    current batch. ``store`` is the writer's first job, which creates the store.
    """
    reader_pool, writer_pool = pools
    V, F, S = len(job.yaws), len(job.faces), job.size
    columns = list(_REQUIRED_COLUMNS) + (["gt_label"] if has_gt else [])
    n_attr = 4 if has_gt else 3
    out = _PointPass([FaceRaster(F, S, n_attr) for _ in range(V)], [0] * V, 0, 0, {})
    batches = sph.batches(columns, job.chunk_size)
    ahead = reader_pool.submit(next, batches, None)
    writes: collections.deque[Any] = collections.deque()
    clock = {"wait_read": 0.0, "project": 0.0, "raster": 0.0, "wait_write": 0.0}
    start = 0
    progress = Progress(f"projecting {Path(sph.path).name}", sph.n_points, logger=logger)
    while True:
        t = time.perf_counter()
        batch = _result(ahead, sph.path)
        clock["wait_read"] += time.perf_counter() - t
        if batch is None:
            break
        ahead = reader_pool.submit(next, batches, None)
        m = batch.num_rows
        cols = {c: sph.to_numpy(batch.column(c), c) for c in columns}
        valid = cols["valid"]
        out.n_valid += int(np.count_nonzero(valid))
        attr = np.empty((m, n_attr), dtype=np.uint8)
        attr[:, 0] = cols["red"]
        attr[:, 1] = cols["green"]
        attr[:, 2] = cols["blue"]
        if has_gt:
            attr[:, 3] = cols["gt_label"]
        rng = np.asarray(cols["range"], dtype=np.float32)
        for v, yaw in enumerate(job.yaws):
            t = time.perf_counter()
            if job.projection == "panorama":
                fc, px = project_to_panorama(
                    cols["x"], cols["y"], cols["z"], valid, face_size=S, yaw_deg=yaw
                )
            else:
                fc, px = project_to_faces(
                    cols["x"], cols["y"], cols["z"], valid, faces=job.faces, face_size=S,
                    yaw_deg=yaw,
                )  # fmt: skip
            t1 = time.perf_counter()
            out.rasters[v].add(fc, px, rng, start=start, attributes=attr)
            out.on_faces[v] += int(np.count_nonzero(fc >= 0))
            t2 = time.perf_counter()
            sl = (v, slice(start, start + m))
            writes.append(writer_pool.submit(_store_points, store, sl, fc, px))
            while len(writes) > max(2 * V, 8):  # bound the memory of queued writes (5 B/point)
                writes.popleft().result()
            clock["project"] += t1 - t
            clock["raster"] += t2 - t1
            clock["wait_write"] += time.perf_counter() - t2
        del cols, attr, rng, valid, batch
        start += m
        progress.update(m)
    progress.close()
    t = time.perf_counter()
    for w in writes:
        w.result()
    store.result()  # raises what creating the store raised
    clock["wait_write"] += time.perf_counter() - t
    out.n_read, out.clock = start, clock
    return out


def _store_points(store: Any, sl: tuple[int, slice], fc: Any, px: Any) -> None:
    store.result().write_points(sl, fc, px)  # the writer's first job: done by now


def _intensity_scaling(
    file_format: str | None, limits: tuple[float, float] | None
) -> dict[str, Any]:
    """How the Parquet's intensity (file units) becomes the ``intensity`` image in [0, 1].

    ``image = clip((intensity - offset) / divisor, 0, 1)`` with, by ``rule``:
    ``las_uint16`` (a LAS/LAZ scan, ``cubeseg.format`` ``las``): offset 0, divisor 65535;
    ``unit`` (any other scan whose valid points' finite intensity ``limits`` lie in
    [0, 1], as E57 and PTX exports store it): offset 0, divisor 1, the value as stored;
    ``scan_range`` (otherwise): the scan's own limits, with a warning, since they differ
    from scan to scan. Returned as the store's ``intensity_scaling`` attribute.
    """
    if file_format == "las":
        return {"rule": "las_uint16", "offset": 0.0, "divisor": _LAS_INTENSITY_MAX}
    if limits is None or (limits[0] >= 0.0 and limits[1] <= 1.0):
        return {"rule": "unit", "offset": 0.0, "divisor": 1.0}
    lo, hi = limits
    logger.warning(
        "cubemap: the scan's intensity spans %g..%g, outside [0, 1]: the intensity image is "
        "scaled by this scan's own limits (rule scan_range), which are not those of other "
        "scans of the scanner",
        lo, hi,
    )  # fmt: skip
    return {"rule": "scan_range", "offset": lo, "divisor": (hi - lo) or 1.0}


def _pixel_intensity(
    sph: SphericalFile, rasters: list[FaceRaster], chunk_size: int
) -> tuple[np.ndarray, dict[str, Any]]:
    """The ``intensity`` image (V, F, S, S) of every view and its scaling.

    One more pass over the Parquet that reads only ``intensity`` (and ``valid``, for the
    limits of :func:`_intensity_scaling`, except for LAS): each batch fills the pixels whose
    nearest point (``point_index``) is in it, so no per-point array is kept. NaN where a
    pixel is empty.
    """
    t = time.perf_counter()
    las = sph.metadata.get("cubeseg.format") == "las"
    index = [r.point_index for r in rasters]
    image = np.full((len(index), *index[0].shape), np.nan, dtype=np.float32)
    lo, hi = math.inf, -math.inf
    start = 0
    for batch in sph.batches(["intensity"] if las else ["intensity", "valid"], chunk_size):
        values = np.asarray(sph.to_numpy(batch.column("intensity"), "intensity"), np.float32)
        stop = start + len(values)
        for v, idx in enumerate(index):
            sel = (idx >= start) & (idx < stop)
            image[v][sel] = values[idx[sel] - start]
        if not las:
            ok = sph.to_numpy(batch.column("valid"), "valid") & np.isfinite(values)
            lo = min(lo, float(values.min(where=ok, initial=math.inf)))
            hi = max(hi, float(values.max(where=ok, initial=-math.inf)))
        start = stop
    scaling = _intensity_scaling(sph.metadata.get("cubeseg.format"), (lo, hi) if lo <= hi else None)
    if scaling["rule"] != "unit":
        image -= np.float32(scaling["offset"])
        image /= np.float32(scaling["divisor"])
        np.clip(image, 0.0, 1.0, out=image)  # NaN stays NaN
    logger.info("cubemap: intensity image %s, %.3f s", scaling, time.perf_counter() - t)
    return image, scaling


def _write_images(
    job: FacesJob, passed: _PointPass, writer: FacesWriter, has_gt: bool,
    previews: tuple[Path, Any, Any] | None,
    intensity: Callable[[], tuple[np.ndarray, dict[str, Any]]] | None = None,
) -> list[list[float]]:  # fmt: skip
    """Write every view's images (and PNG previews); return the filled share of each face.

    ``previews`` is ``(folder, pool, PIL import future)`` or None; ``intensity`` None or
    what waits for :func:`_pixel_intensity` (run in another thread meanwhile).
    """
    arrays = writer.create_images(
        len(job.yaws), len(job.faces), job.size, gt=has_gt, intensity=intensity is not None
    )
    filled: list[list[float]] = []
    tiles_of_views: list[list[Any]] = []
    pending: list[Any] = []
    if previews is not None:
        previews[2].result()
    for v, raster in enumerate(passed.rasters):
        attrs = raster.attributes
        idx, depth, count = raster.images()
        empty = idx < 0
        rgb = np.ascontiguousarray(attrs[..., :3])
        rgb[empty] = 0
        gt = None
        if has_gt:
            gt = (attrs[..., 3] == 1).astype(np.uint8)
            gt[empty] = 0
        if previews is not None:  # first, so that the PNGs encode while Zarr writes
            tiles, jobs = _preview_images(rgb, gt, job.faces, v, previews[0], previews[1])
            tiles_of_views.append(tiles)
            pending.extend(jobs)
        arrays["rgb"][v] = rgb
        arrays["depth"][v] = depth
        arrays["point_index"][v] = idx
        arrays["count"][v] = count
        if has_gt:
            arrays["gt_mask"][v] = gt
        filled.append([float(1.0 - e.mean()) for e in empty])
    if intensity is not None:
        arrays["intensity"][...] = intensity()[0]
    if previews is not None:
        folder, pool, _ = previews
        overview = folder / "overview.png"
        pending.append(pool.submit(_overview, tiles_of_views, job.faces, job.yaws, overview))
        for p in pending:
            p.result()  # re-raises a failed PNG write
    return filled


def _check_points(sph: SphericalFile, passed: _PointPass) -> None:
    if passed.n_read != sph.n_points:
        raise invalid(
            "spherical", sph.path,
            f"read {passed.n_read} rows but the footer says {sph.n_points}; it is truncated",
        )  # fmt: skip
    if passed.n_valid == 0:
        raise EmptyScanError(
            f"{sph.path}: none of the {sph.n_points} points is valid (finite, range >= "
            "min_range); expected at least one - check the scan and projection.min_range"
        )


def write_faces(
    spherical_path: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    *,
    preview_dir: str | os.PathLike[str] | None = None,
    face_size: int = 512,
    faces: Sequence[str] = DEFAULT_FACES,
    yaw_offsets_deg: Sequence[float] = (0,),
    chunk_size: int = _POINT_CHUNK,
    projection: str = "cube",
) -> dict[str, Any]:
    """Project a spherical Parquet scan onto cube faces and write the Faces Zarr v3 store.

    Parameters
    ----------
    spherical_path
        Spherical Parquet (columns ``x, y, z, range, valid, red, green, blue`` and
        optionally ``gt_label`` and ``intensity``; :func:`cubeseg.io.stores.open_spherical`).
        With ``intensity`` the store gets the ``intensity`` image (docs/projection.md).
    out_path
        Zarr v3 store to write (``results/faces/{scan}.zarr``, made by
        :func:`cubeseg.io.stores.create_faces`), written atomically.
    preview_dir
        Folder for PNG previews (``v{view}_{face}.png``, ``v{view}_{face}_gt.png`` with
        ground truth, ``overview.png``), written atomically; None writes none.
    face_size
        Face image side S (pixels), >= 8.
    faces
        Faces to write, among px, nx, py, ny, pz, nz.
    yaw_offsets_deg
        One cube per yaw offset (views); points are rotated by ``-offset`` about z.
    chunk_size
        Points read per Parquet batch and the Zarr chunk length of the per-point arrays.
    projection
        ``"cube"`` (the method) or ``"panorama"``: equirectangular tiles instead of cube
        faces (:func:`project_to_panorama`; ``faces`` is then ignored and the store's
        faces are :data:`PANORAMA_TILES`, attribute ``projection``), for the ablation of
        the paper's argument against panoramas.

    Returns
    -------
    dict
        Summary: ``scan``, ``n_points``, ``n_valid``, ``faces``, ``yaw_offsets_deg``,
        ``face_size``, ``points_on_faces`` (per view), ``filled_fraction`` (per view and
        face), ``has_gt``, ``has_intensity``.

    Raises
    ------
    FormatError
        The Parquet lacks a required column.
    EmptyScanError
        The scan has no valid point.
    ConfigError
        Bad ``faces``, ``face_size`` or ``yaw_offsets_deg``.

    Notes
    -----
    Memory: the Parquet is streamed in batches of ``chunk_size`` points (about 45 bytes
    per point, 45 MB at 1 M; two batches are alive: the one being projected and the one
    read ahead), and up to ``max(2 * views, 8)`` batches of per-point results (5 bytes per
    point) wait for the writer thread; per view the rasteriser holds 15-16 bytes per
    pixel (16 MB for 4 faces of 512 x 512). A scan with intensity costs one more pass over
    its ``intensity`` column (a batch at a time) and 12 bytes per pixel and view while it
    runs (point index and the float32 image). Nothing scales with the number of points: a
    20 M point scan peaks at 0.2-0.3 GB of anonymous memory, plus the pages of the
    memory-mapped Parquet it touches (benchmarks/bench_projection.py).
    """
    t_start = time.perf_counter()
    from cubeseg import __version__

    job = _check_job(face_size, faces, yaw_offsets_deg, chunk_size, projection)
    # memory-mapped: measured a third of the CPU
    sph = open_spherical(spherical_path, columns=_REQUIRED_COLUMNS, memory_map=True)
    has_gt = "gt_label" in sph.names
    has_intensity = "intensity" in sph.names
    scan = sph.metadata.get("cubeseg.scan", sph.path.stem)
    n = sph.n_points
    if n == 0:
        raise EmptyScanError(f"{sph.path}: the scan has no points; expected at least one")
    logger.info(
        "cubemap %s: %d points, faces %s, S=%d, views %s", scan, n, job.faces, job.size, job.yaws
    )
    with contextlib.ExitStack() as stack:
        tmp = stack.enter_context(atomic_output(out_path, directory=True))
        pools = tuple(
            stack.enter_context(ThreadPoolExecutor(1, thread_name_prefix=name))
            for name in ("read", "write")
        )
        store = pools[1].submit(create_faces, tmp, len(job.yaws), n, min(job.chunk_size, n))
        previews = None
        if preview_dir is not None:
            tmp_prev = stack.enter_context(atomic_output(preview_dir, directory=True))
            # PNG previews at the end: two threads (zlib releases the GIL), which import PIL
            # now, while the compiled kernels below leave the GIL free (measured 0.05 s).
            pool = stack.enter_context(ThreadPoolExecutor(2, thread_name_prefix="preview"))
            previews = (tmp_prev, pool, pool.submit(importlib.import_module, "PIL.ImageDraw"))
        t0 = time.perf_counter()
        passed = _point_pass(job, sph, has_gt, store, pools)
        clock = passed.clock
        clock["points_total"] = time.perf_counter() - t0
        clock["set_up"] = t0 - t_start
        logger.info(
            "cubemap %s: per-point pass %s", scan, {k: round(v, 3) for k, v in clock.items()}
        )
        _check_points(sph, passed)
        writer = store.result()
        intensity = None
        if has_intensity:  # the reader thread is free: read while the other images are written
            pending = pools[0].submit(_pixel_intensity, sph, passed.rasters, job.chunk_size)
            intensity = functools.partial(_result, pending, sph.path)
        filled = _write_images(job, passed, writer, has_gt, previews, intensity)
        t_images = time.perf_counter()
        attrs: dict[str, Any] = {
            "faces": list(job.faces),
            "yaw_offsets_deg": job.yaws,
            "face_size": job.size,
            "scan": scan,
            "source_sha256": sph.metadata.get("cubeseg.source_sha256", ""),
            "cubeseg_version": __version__,
            "n_points": n,
            "n_valid": passed.n_valid,
            "projection": job.projection,
            "has_intensity": has_intensity,
        }
        if intensity is not None:
            attrs["intensity_scaling"] = intensity()[1]
        if job.projection == "cube":
            attrs["face_bases"] = {k: [list(b) for b in FACE_BASES[k]] for k in job.faces}
        writer.finish(attrs)  # attributes, coordinate arrays, consolidated metadata

    summary = {
        "scan": scan,
        "n_points": n,
        "n_valid": passed.n_valid,
        "faces": list(job.faces),
        "yaw_offsets_deg": job.yaws,
        "face_size": job.size,
        "points_on_faces": passed.on_faces,
        "filled_fraction": filled,
        "has_gt": has_gt,
        "has_intensity": has_intensity,
    }
    logger.info(
        "cubemap %s: images and previews %.3f s, store finished %.3f s",
        scan, t_images - t0 - clock["points_total"], time.perf_counter() - t_images,
    )  # fmt: skip
    logger.info("cubemap %s done: %s", scan, json.dumps(summary))
    return summary
