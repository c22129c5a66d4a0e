"""Reprojection of cube-face predictions onto the scan's points (paper section 2.3).

The U-Net predicts a stem probability for every pixel of every written cube face
(``results/predictions/{dataset}/{scan}.zarr``). This module carries those
probabilities back to the points that fell into the pixels
(``results/faces/{scan}.zarr`` tells, per view, which face and pixel each point
fell in), averages them over the views, thresholds them and writes the labelled
scan through :mod:`cubeseg.io.lasout`.

Two modes (config ``reprojection.mode``):

``pixel``
    The paper's rule: every point of a pixel takes that pixel's probability,
    including the points hidden behind the pixel's nearest point.
``depth``
    Ours: a point takes its pixel's probability in a view only when it lies at
    the depth the pixel shows, ``range <= depth * (1 + depth_tolerance)``.
    A point hidden behind the nearest point in every view that saw it takes the
    mean probability of its ``neighbours`` nearest 3D neighbours among the
    directly labelled points.

See ``docs/reprojection.md`` for the exact rules and the output format.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cubeseg import kernels
from cubeseg.errors import ConfigError
from cubeseg.io.formats import GRID_FORMATS, SCAN_SUFFIXES
from cubeseg.io.lasout import write_labeled_las
from cubeseg.io.stores import (
    check_faces_match_spherical,
    invalid,
    open_faces,
    open_predictions,
    open_spherical,
    read_ground,
)
from cubeseg.memory import keep_freed, trim
from cubeseg.pointcloud.arrays import finite_rows
from cubeseg.progress import Progress
from cubeseg.projection.neighbours import _borrow

__all__ = ["MODES", "ReprojectSettings", "label_scan", "refine_labels", "reproject_probabilities"]

logger = logging.getLogger(__name__)

#: Valid values of ``reprojection.mode``.
MODES: tuple[str, ...] = ("pixel", "depth")

#: Points per block of a view's face/pixel arrays (bounds the per-view temporaries); a
#: multiple of the faces store's chunks of 1 M points.
_VIEW_BLOCK = 4_000_000
#: The spherical Parquet's columns that reprojection reads.
_COLUMNS = ("range", "x", "y", "z", "valid")

#: Freed memory a reprojection job keeps for its next arrays (:func:`cubeseg.memory.keep_freed`):
#: about what 22 M points free between two steps; beyond it the rest goes back.
_KEEP_FREED = 1_500_000_000
#: Scans above this many points keep nothing: their arrays leave holes in the heap that the
#: next, larger ones cannot use (at 99.4 M points the job's peak rose from 5.41 to 6.39 GB).
_KEEP_FREED_POINTS = 30_000_000


def _check_mode(mode: str) -> None:
    if mode not in MODES:
        raise ConfigError(
            f"reprojection.mode is {mode!r}; expected one of {', '.join(MODES)}. "
            "Set reprojection: {mode: depth} (ours) or {mode: pixel} (the paper's) in the config."
        )


@dataclass(frozen=True)
class ReprojectSettings:
    """The settings of :func:`label_scan` (config ``reprojection``, ``ground.forbid_stem`` and
    ``refinement``).

    Attributes
    ----------
    mode, depth_tolerance, neighbours
        See :func:`reproject_probabilities`.
    threshold
        ``stem_label = stem_prob >= threshold`` (NaN -> 0).
    engine
        ``"auto"``, ``"laspy"`` or ``"pdal"``, see :func:`cubeseg.io.lasout.write_labeled_las`.
    forbid_ground
        Config ``ground.forbid_stem``: the ground file's ground points get ``stem_label = 0``
        whatever their probability (``stem_prob`` keeps the network's value).
    refinement
        Settings of :func:`cubeseg.pointcloud.refine.refine_stems` and, with ``complete``
        (default true), of :func:`cubeseg.pointcloud.refine.complete_stems` (config
        ``refinement``, without ``enabled``), or ``None``: then every cluster of stem points
        is an instance and nothing is completed. Either way the instances are written as
        ``stem_instance`` (uint32, 0 = not stem).
    las_classes
        Config ``reprojection.las_classes``: the LAS classes written (ground from the ground
        file), see :func:`cubeseg.io.lasout.write_labeled_las`; None leaves
        ``classification`` as in the source.
    """

    mode: str = "depth"
    depth_tolerance: float = 0.05
    threshold: float = 0.5
    neighbours: int = 8
    engine: str = "auto"
    forbid_ground: bool = True
    refinement: Mapping[str, Any] | None = None
    las_classes: Mapping[str, Any] | None = None

    @classmethod
    def from_config(
        cls,
        reprojection: Mapping[str, Any],
        *,
        forbid_ground: bool = True,
        refinement: Mapping[str, Any] | None = None,
    ) -> ReprojectSettings:
        """The settings of config ``reprojection`` (an unknown key raises TypeError), with
        ``ground.forbid_stem`` and ``refinement`` (or None)."""
        return cls(**reprojection, forbid_ground=forbid_ground, refinement=refinement)


def _as_int(values: Any, dtype: type[np.integer], name: str) -> np.ndarray:
    """``values`` as a contiguous array of ``dtype``; a value that does not fit raises."""
    a = np.asarray(values)
    if a.dtype == dtype:
        return np.ascontiguousarray(a)
    if a.dtype.kind not in "iu":
        raise ValueError(f"{name} has dtype {a.dtype}; expected integers ({np.dtype(dtype)})")
    info = np.iinfo(dtype)
    if a.size and (int(a.min()) < info.min or int(a.max()) > info.max):
        raise ValueError(f"{name} holds values outside {np.dtype(dtype)}'s range")
    return a.astype(dtype)


def _reproject(
    face: Any,
    pixel: Any,
    rng: np.ndarray,
    depth: Any,
    prob: Any,
    *,
    xyz: np.ndarray | None,
    mode: str,
    depth_tolerance: float,
    neighbours: int,
    finite: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, int]]:
    """Core of :func:`reproject_probabilities`: ``(stem_prob, n_views, n_direct, counts)``,
    ``n_direct`` (N,) uint8 the views that labelled each point directly, ``counts`` for the
    log. ``finite``: :func:`finite_rows` of ``xyz`` when the caller has it."""
    _check_mode(mode)
    if depth_tolerance <= 0 or not np.isfinite(depth_tolerance):
        raise ConfigError(
            f"reprojection.depth_tolerance is {depth_tolerance!r}; expected a number > 0 "
            "(a relative range tolerance, e.g. 0.05 for 5 %)."
        )
    if int(neighbours) < 1:
        raise ConfigError(
            f"reprojection.neighbours is {neighbours!r}; expected an integer >= 1 (e.g. 8)."
        )
    neighbours = int(neighbours)

    n_v, n = _check_shapes(face, pixel, rng, depth, prob, xyz, mode)
    rng = np.asarray(rng)
    _, n_f, s, s2 = (int(x) for x in depth.shape)
    face_pixels = s * s2
    factor = 1.0 + float(depth_tolerance)

    prob_sum = np.zeros(n, dtype=np.float64)
    n_direct = np.zeros(n, dtype=np.uint8)
    n_views = np.zeros(n, dtype=np.uint8)
    for v in range(n_v):
        prob_v = np.ascontiguousarray(prob[v], dtype=np.float32).reshape(-1)
        depth_v = (
            np.ascontiguousarray(depth[v], dtype=np.float32).reshape(-1)
            if mode == "depth"
            else None
        )
        # points in blocks (bounded temporaries); one pass of the C kernel per block
        for start in range(0, n, _VIEW_BLOCK):
            stop = min(start + _VIEW_BLOCK, n)
            bad = kernels.gather(
                _as_int(face[v, start:stop], np.int8, "face"),
                _as_int(pixel[v, start:stop], np.int32, "pixel"),
                np.ascontiguousarray(rng[start:stop], dtype=np.float64),
                prob_v,
                depth_v,
                factor,
                face_pixels,
                prob_sum[start:stop],
                n_direct[start:stop],
                n_views[start:stop],
            )
            if bad:
                raise ValueError(
                    f"view {v}: face/pixel indices out of range for {n_f} faces of {s}x{s2} pixels"
                )

    stem_prob = np.full(n, np.nan, dtype=np.float32)
    direct = n_direct > 0
    stem_prob[direct] = (prob_sum[direct] / n_direct[direct]).astype(np.float32)
    del prob_sum
    hidden = (n_views > 0) & ~direct
    counts = {
        "n_points": n,
        "n_seen": int(np.count_nonzero(n_views)),
        "n_direct": int(np.count_nonzero(direct)),
        "n_hidden": int(np.count_nonzero(hidden)),
        "n_filled": 0,
        "n_tied": 0,
    }
    if mode == "depth" and counts["n_hidden"] > 0:
        assert xyz is not None
        xyz = np.asarray(xyz, dtype=np.float64)
        if finite is None:
            finite = finite_rows(xyz)
        direct &= finite  # the donors
        takers = np.flatnonzero(hidden & finite)
        n_donors = int(np.count_nonzero(direct))
        if n_donors == 0 or takers.size == 0:
            logger.warning(
                "%d hidden points but %d directly labelled points with finite coordinates: "
                "hidden points stay unlabelled (NaN)",
                takers.size,
                n_donors,
            )
        else:
            k = min(neighbours, n_donors)
            stem_prob[takers], counts["n_tied"] = _borrow(xyz, direct, takers, stem_prob, k)
            counts["n_filled"] = int(takers.size)
    return stem_prob, n_views, n_direct, counts


def _check_shapes(
    face: Any, pixel: Any, rng: Any, depth: Any, prob: Any, xyz: np.ndarray | None, mode: str
) -> tuple[int, int]:
    """The number of views and of points of :func:`_reproject`'s arrays; ValueError when their
    shapes do not fit together."""
    n_v, n = (int(s) for s in face.shape)
    if tuple(pixel.shape) != (n_v, n):
        raise ValueError(f"face has shape {face.shape} but pixel has shape {pixel.shape}")
    rng = np.asarray(rng)
    if rng.shape != (n,):
        raise ValueError(f"rng has shape {rng.shape}; expected ({n},) like face's second axis")
    if tuple(depth.shape) != tuple(prob.shape) or len(depth.shape) != 4:
        raise ValueError(
            f"depth {depth.shape} and prob {prob.shape} must both be (V, F, S, S) and equal"
        )
    if int(depth.shape[0]) != n_v:
        raise ValueError(f"depth has {depth.shape[0]} views but face has {n_v}")
    if mode == "depth" and xyz is None:
        raise ValueError("depth mode needs xyz (N, 3) to label hidden points by 3D neighbours")
    if xyz is not None and np.shape(xyz) != (n, 3):
        raise ValueError(f"xyz has shape {np.shape(xyz)}; expected ({n}, 3)")
    if n_v > 255:
        raise ValueError(f"{n_v} views do not fit n_views (uint8); at most 255 are supported")

    return n_v, n


def reproject_probabilities(
    face: np.ndarray,
    pixel: np.ndarray,
    rng: np.ndarray,
    depth: np.ndarray,
    prob: np.ndarray,
    *,
    xyz: np.ndarray | None = None,
    mode: str = "depth",
    depth_tolerance: float = 0.05,
    neighbours: int = 8,
) -> tuple[np.ndarray, np.ndarray]:
    """Carry per-pixel stem probabilities back to the points.

    Parameters
    ----------
    face
        (V, N) int8, per view the index of the written face each point fell on,
        -1 when on no written face (or invalid). A Zarr array works too: it is read
        one view at a time.
    pixel
        (V, N) int32, ``row * S + col`` of the point's pixel, -1 where ``face`` is -1.
    rng
        (N,) float32 range of each point from the scanner (m), the Parquet ``range``.
    depth
        (V, F, S, S) float32 nearest range per pixel (m), NaN where empty.
    prob
        (V, F, S, S) float32 stem probability per pixel, NaN where empty.
    xyz
        (N, 3) float64 scanner-centred coordinates; needed in ``depth`` mode to
        label hidden points from their 3D neighbours.
    mode
        ``"pixel"`` (the paper: every point of a pixel takes its probability) or
        ``"depth"`` (a point takes it only if ``rng <= depth * (1 + depth_tolerance)``).
    depth_tolerance
        Relative range tolerance of ``depth`` mode (> 0).
    neighbours
        Number of nearest directly labelled 3D neighbours whose mean labels a
        hidden point in ``depth`` mode.

    Returns
    -------
    stem_prob
        (N,) float32 in [0, 1]; NaN for points that no view labelled (on no
        written face, or hidden with no labelled point to borrow from).
    n_views
        (N,) uint8, number of views in which the point lies on a written face
        (hidden points count as seen).

    Raises
    ------
    ConfigError
        Unknown ``mode`` (the message lists the valid ones), ``depth_tolerance``
        <= 0 or ``neighbours`` < 1.
    ValueError
        Arrays of inconsistent shapes, or ``depth`` mode without ``xyz``.

    Notes
    -----
    Per view: a point on face ``f`` at pixel ``p`` reads ``prob[v, f].flat[p]``.
    It is *directly labelled* in that view when that probability is finite and,
    in ``depth`` mode, ``rng <= depth[v, f].flat[p] * (1 + depth_tolerance)``
    (compared in float64; the pixel's winning point always passes). A point's
    ``stem_prob`` is the mean over the views that directly labelled it.
    In ``depth`` mode a point that lies on a written face in at least one view
    but is directly labelled in none (hidden behind the pixel's winner every
    time) takes the unweighted mean ``stem_prob`` of its ``min(neighbours, M)``
    nearest neighbours (Euclidean, in ``xyz``) among the M directly labelled
    points; where several are at the k-th distance, the mean of all the points at
    that distance or nearer (the answer never depends on the order in which a search
    meets equally distant points). In ``pixel`` mode there are no hidden
    points (a NaN pixel probability leaves its points NaN).

    Memory, for N points (views are processed one at a time, so V does not
    multiply it): ``14 N`` bytes of result/accumulator arrays (float64 sum,
    float32 result, two uint8 counts), 13 bytes per point of a block of 4 M points
    while a view goes through :func:`cubeseg.kernels.gather`, then in ``depth`` mode
    4 bytes per directly labelled point (their indices) and one KD-tree at a time (about
    36 bytes per donor it holds): over all of them up to 20 M, else over a slab of at most
    20 M and its margin, and once over those in the cubes around the hidden points that
    need more (see ``cubeseg.projection.neighbours._borrow``; this second tree grows with
    the scan's isolated hidden points). Time is dominated by the trees' builds and the
    hidden points' queries (both on the kernels' threads).
    """
    stem_prob, n_views, _, _ = _reproject(
        face,
        pixel,
        rng,
        depth,
        prob,
        xyz=xyz,
        mode=mode,
        depth_tolerance=depth_tolerance,
        neighbours=neighbours,
    )
    return stem_prob, n_views


def _points(cols: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xyz, range, valid) of the spherical Parquet's columns (read with ``xyz=True``);
    invalid points' xyz are NaN."""
    valid = np.asarray(cols.pop("valid"), dtype=bool)
    xyz = cols.pop("xyz")
    rng = np.asarray(cols.pop("range"), dtype=np.float32)
    xyz[~valid] = np.nan  # invalid points never donate to hidden points
    return xyz, rng, valid


def refine_labels(
    xyz: np.ndarray,
    stem_label: np.ndarray,
    height: np.ndarray | None,
    ground: np.ndarray | None,
    refinement: Mapping[str, Any] | None,
    finite: np.ndarray | None = None,
    stations: Any = None,
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """The 3D refinement and, when configured, the completion (:mod:`cubeseg.pointcloud.refine`).

    ``refinement`` None: no shape tests, every cluster of stem points is an instance and
    nothing is completed. ``ground`` (or None) are the points the completion must not label.
    ``stations`` (a :class:`cubeseg.pointcloud.sight.Stations`, or None: one scanner at the
    origin) are the scanners of a plot's points, for the line-of-sight tests.
    """
    from cubeseg.pointcloud.refine import (
        COMPLETE_DEFAULTS,
        RefineSettings,
        complete_stems,
        refine_stems,
    )

    settings = {} if refinement is None else dict(refinement)
    complete = bool(settings.pop("complete", refinement is not None))
    completion = {k: settings.pop(k, v) for k, v in COMPLETE_DEFAULTS.items()}
    tests = (
        RefineSettings.unrefined() if refinement is None else RefineSettings.from_config(settings)
    )
    sight = {} if stations is None else {"stations": stations}
    stem_label, stem_instance, counts = refine_stems(
        xyz, stem_label, tests, height_m=height, finite=finite, **sight
    )
    counts["completed"] = 0
    if complete:
        trim()  # the refinement's freed temporaries
        stem_label, stem_instance, counts["completed"] = complete_stems(
            xyz,
            stem_label,
            stem_instance,
            ground=ground,
            height_m=height,
            band_m=tests.band_m,
            in_place=True,  # refine_stems' own arrays: no copies
            finite=finite,
            **completion,
        )
    return stem_label, stem_instance, counts


def label_scan(
    spherical_parquet: str | os.PathLike[str],
    faces_zarr: str | os.PathLike[str],
    predictions_zarr: str | os.PathLike[str],
    scan_path: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    settings: ReprojectSettings | None = None,
    *,
    scan_index: int | None = None,
    ground_parquet: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Label every point of a scan from its face predictions and write the labelled LAZ.

    Parameters
    ----------
    spherical_parquet
        ``results/spherical/{scan}.parquet`` (columns ``range, x, y, z, valid`` are read).
    faces_zarr
        ``results/faces/{scan}.zarr`` (``face``, ``pixel``, ``depth`` are read).
    predictions_zarr
        ``results/predictions/{dataset}/{scan}.zarr`` (``prob`` is read).
    scan_path
        The source scan (LAS/LAZ, E57 or PTX) whose points are copied to the output.
    out_path
        Labelled LAZ (``results/labeled/{dataset}/{scan}.laz``), written atomically.
    settings
        :class:`ReprojectSettings` (mode, threshold, refinement, LAS classes, ...); ``None``:
        the defaults.
    scan_index
        Which scan of a multi-scan E57/PTX source (config ``scans.NAME.scan_index``);
        unused for LAS/LAZ. The LAS intensity of an E57/PTX source is scaled with the
        min/max of the Parquet's ``intensity`` column (see
        :func:`cubeseg.io.lasout.intensity_to_u16`).
    ground_parquet
        ``results/ground/{scan}.parquet``: with ``settings.forbid_ground`` (config
        ``ground.forbid_stem``) its ground points get ``stem_label = 0`` whatever their
        probability (``stem_prob`` keeps the network's value); its heights above ground
        feed the refinement's base test.

    Returns
    -------
    dict
        ``out`` (path), ``mode``, ``threshold``, ``n_points``, ``n_seen`` (on a
        written face in some view), ``n_direct`` (directly labelled), ``n_hidden``,
        ``n_filled`` (hidden points labelled from neighbours), ``n_tied`` (those of them with
        neighbours tied at the k-th distance), ``n_ground_unlabelled``
        (stem at the threshold but ground), ``n_stem``, ``n_instances`` and the
        refinement's counts (``refine_*``).

    Raises
    ------
    FormatError
        A store or the Parquet lacks an array/column, or the three do not belong
        together (scan, face size, faces, views, number of points); the message
        names both files.
    ConfigError
        Unknown mode or engine, bad tolerance/threshold.

    Notes
    -----
    Memory for N points: the Parquet columns (``29 N`` bytes: float32 range,
    float64 x/y/z, bool valid), the per-point face/pixel of one view at a time
    (``5 N``), the working arrays of :func:`reproject_probabilities` and its
    KD-trees (see there) and the output columns (``10 N``). The LAZ is then streamed in
    chunks of 1 M points. Up to 30 M points, up to 1.5 GB of freed memory is kept for the
    next arrays; Arrow's pool and the rest of the heap are given back between the steps
    (:func:`cubeseg.memory.keep_freed`, :func:`cubeseg.memory.trim`). Measured: 2.38-2.40 GB
    (``ru_maxrss``) for a 21.7 M-point scan, 5.20 GB (Snakemake's ``max_rss``; 5.55 GB
    ``ru_maxrss``) for a 99.4 M-point one, the peaks in the neighbour search and in the 3D
    refinement and completion (docs/performance.md).
    """
    cfg = ReprojectSettings() if settings is None else settings
    _check_mode(cfg.mode)
    if not 0.0 <= float(cfg.threshold) <= 1.0:
        raise ConfigError(
            f"reprojection.threshold is {cfg.threshold!r}; expected a number in [0, 1] (e.g. 0.5)."
        )
    sph = open_spherical(spherical_parquet, columns=_COLUMNS)
    with keep_freed(_KEEP_FREED if sph.n_points <= _KEEP_FREED_POINTS else 0):
        steps = Progress(f"reproject {Path(out_path).name}", 4, unit="steps", logger=logger)
        steps.update(0, note="reading the spherical Parquet and the stores")
        cols = sph.read(_COLUMNS, xyz=True)
        faces = open_faces(faces_zarr, ("face", "pixel", "depth"))
        pred = open_predictions(predictions_zarr, faces, faces_zarr)
        check_faces_match_spherical(faces, faces_zarr, sph)

        xyz, rng, valid = _points(cols)
        finite = finite_rows(xyz)  # once for every step

        steps.update(1, note="the views' probabilities and the hidden points' neighbours")
        stem_prob, n_views, n_direct, counts = _reproject(
            faces["face"],
            faces["pixel"],
            rng,
            faces["depth"][...],
            pred["prob"][...],
            xyz=xyz,
            mode=cfg.mode,
            depth_tolerance=cfg.depth_tolerance,
            neighbours=cfg.neighbours,
            finite=finite,
        )
        del rng
        trim()  # the views' and the neighbour search's freed temporaries
        bad = int(np.count_nonzero(n_views[~valid]))
        if bad:
            raise invalid(
                "faces", faces_zarr,
                f"it puts {bad} points on a face that the spherical Parquet {spherical_parquet} "
                "marks invalid (out of step)",
            )  # fmt: skip
        with np.errstate(invalid="ignore"):
            stem_label = (stem_prob >= float(cfg.threshold)).astype(np.uint8)  # NaN -> 0
        stem_label[n_views == 0] = 0
        ground, height, keep_off = _ground_rule(
            ground_parquet, cfg, sph.n_points, stem_label, counts
        )
        steps.update(1, note="the 3D refinement")
        stem_label, stem_instance, refine_counts = refine_labels(
            xyz, stem_label, height, keep_off, cfg.refinement, finite
        )
        del xyz, height, finite
        counts.update({f"refine_{k}": v for k, v in refine_counts.items()})
        counts["n_instances"] = refine_counts["kept"]
        counts["n_stem"] = int(np.count_nonzero(stem_label))
        _log_counts(scan_path, counts, cfg)
        limits = None
        if SCAN_SUFFIXES.get(Path(scan_path).suffix.lower()) in GRID_FORMATS:
            limits = sph.intensity_limits()
        steps.update(1, note="writing the labelled LAZ")
        write_labeled_las(
            scan_path,
            out_path,
            {
                "stem_prob": stem_prob,
                "stem_label": stem_label,
                "n_views": n_views,
                "n_direct": n_direct,
                "stem_instance": stem_instance,
            },
            engine=cfg.engine,
            scan_index=scan_index,
            intensity_limits=limits,
            las_classes=cfg.las_classes,
            ground=ground,
        )
        steps.update(1)
        steps.close()
        return {
            "out": str(out_path),
            "mode": cfg.mode,
            "threshold": float(cfg.threshold),
            **counts,
        }


def _ground_rule(
    ground_parquet: str | os.PathLike[str] | None,
    cfg: ReprojectSettings,
    n_points: int,
    stem_label: np.ndarray,
    counts: dict[str, Any],
) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """The ground file's flags and heights (None, None without one) and the points the
    refinement must not label (the ground with ``forbid_ground``, else None); with
    ``forbid_ground`` the ground points lose their stem label here (counted in
    ``counts["n_ground_unlabelled"]``)."""
    counts["n_ground_unlabelled"] = 0
    if ground_parquet is None:
        return None, None, None
    ground, height = read_ground(ground_parquet, n_points)
    trim()  # what the Parquet read left in Arrow's pool and the heap
    if not cfg.forbid_ground:
        return ground, height, None
    counts["n_ground_unlabelled"] = int(np.count_nonzero(stem_label[ground]))
    stem_label[ground] = 0
    return ground, height, ground


def _log_counts(
    scan_path: str | os.PathLike[str], counts: Mapping[str, Any], cfg: ReprojectSettings
) -> None:
    """The log line of one labelled scan."""
    logger.info(
        "%s: %d points, %d seen, %d directly labelled, %d hidden (%d from neighbours, %d of "
        "them with neighbours tied at the k-th distance), %d stem at threshold %.3g (mode %s), "
        "%d more were ground",
        Path(scan_path).name,
        counts["n_points"],
        counts["n_seen"],
        counts["n_direct"],
        counts["n_hidden"],
        counts["n_filled"],
        counts["n_tied"],
        counts["n_stem"],
        cfg.threshold,
        cfg.mode,
        counts["n_ground_unlabelled"],
    )
