"""3DFin as a peer of cubeseg's networks: its stems as a labelled LAZ and a tree table.

3DFin (Laino et al. 2024, https://github.com/3DFin/3DFin) finds stems in a
height-normalised horizontal stripe by their verticality, individualises trees by the
distance of every point to the stem axes and fits circles along each stem. Its algorithms
are the ``dendromatics`` package (GPL-3.0-or-later), which cannot share cubeseg's
environment (it pins laspy, scipy and scikit-learn below ours). It therefore runs in its own
virtual environment (``make env-3dfin`` makes ``.venv-3dfin``) as a separate process:
:mod:`cubeseg.peers.threedfin_runner`, started with that environment's interpreter, calls
dendromatics with 3DFin's default parameters and writes its results to a ``.npz``; this
module turns them into the outputs the evaluation and the inventory read:

* ``results/labeled/3dfin/{scan}.laz``: every point of the scan with ``stem_label``,
  ``stem_instance`` (3DFin's stem points and their tree, 1..K, 0 = not stem),
  ``stem_prob`` (the label as 0/1: 3DFin gives no probability) and ``threedfin_z0``
  (3DFin's height above its own terrain model);
* ``results/inventory/3dfin/{scan}.csv``: one row per tree, the columns of
  :data:`cubeseg.inventory.table.INVENTORY_COLUMNS`.

See ``docs/threedfin.md``.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from cubeseg.errors import ConfigError, CubesegError, FormatError
from cubeseg.inventory.table import INVENTORY_COLUMNS
from cubeseg.io.files import atomic_output
from cubeseg.io.lasout import write_labeled_las
from cubeseg.io.pose import quaternion_to_matrix
from cubeseg.io.stores import open_spherical
from cubeseg.peers import threedfin_runner as runner

__all__ = [
    "CONFIG_KEY",
    "INSTALL_COMMAND",
    "PEER_NAME",
    "REQUIREMENT",
    "PeerRunError",
    "ThreeDFinResult",
    "check_peer_python",
    "label_scan_threedfin",
    "resolve_peer_python",
    "run_threedfin",
    "scanner_to_file_frame",
    "threedfin_point_labels",
    "threedfin_tree_table",
]

log = logging.getLogger(__name__)

#: The model name of the peer in ``results/labeled/``, ``results/inventory/`` and metrics.csv.
PEER_NAME = "3dfin"
#: The config key naming the peer's interpreter.
CONFIG_KEY = "peers.threedfin.python"
#: What the peer environment must hold (3DFin 0.6.0 installs exactly this).
REQUIREMENT = f"dendromatics[dendroptimized]=={runner.DENDROMATICS_VERSION}"
#: How to make the peer environment, from the repository root.
INSTALL_COMMAND = (
    f"`make env-3dfin` in the repository (or: `python3 -m venv .venv-3dfin && "
    f".venv-3dfin/bin/python -m pip install '{REQUIREMENT}'`)"
)

_RUNNER = Path(runner.__file__).resolve()
_CHECK_TIMEOUT_S = 300
_FORMAT = runner.FORMAT


class PeerRunError(CubesegError, RuntimeError):
    """The peer process failed; the message holds the end of its output."""


@dataclass
class ThreeDFinResult:
    """What the runner returns for one cloud (arrays of ``threedfin_runner.OUTPUT_KEYS``).

    ``arrays`` holds every array of the runner's ``.npz`` (``z0``, ``stem_index``,
    ``stem_tree``, ``section_tree``, ``dbh``, ...), ``info`` its JSON record (versions,
    parameters, timings, counts, 3DFin's terrain warning).
    """

    arrays: dict[str, np.ndarray]
    info: dict[str, Any]


# --------------------------------------------------------------------------- environment


def resolve_peer_python(python: str | os.PathLike[str], base: str | os.PathLike[str] = ".") -> Path:
    """The peer interpreter's path; raise :class:`ConfigError` when it does not exist.

    Parameters
    ----------
    python
        ``peers.threedfin.python``; a relative path is taken relative to ``base``.
    base
        Folder of relative paths (the workflow passes the repository root, where
        ``make env-3dfin`` makes ``.venv-3dfin``).

    Returns
    -------
    pathlib.Path
        The interpreter (not resolved through symbolic links: a venv's ``python`` is one).
    """
    path = Path(python)
    if not path.is_absolute():
        path = Path(base) / path
    if not (path.is_file() and os.access(path, os.X_OK)):
        raise ConfigError(
            f"{CONFIG_KEY} is {str(python)!r}, but {path} is not an executable Python "
            f"interpreter. 3DFin runs in its own environment: make it with {INSTALL_COMMAND}, "
            f"or set {CONFIG_KEY} to a Python that has {REQUIREMENT}; or set "
            "peers.threedfin.enabled: false."
        )
    return path


def check_peer_python(python: str | os.PathLike[str]) -> dict[str, str | None]:
    """Check that an interpreter can run the 3DFin peer; return its package versions.

    Parameters
    ----------
    python
        The interpreter (see :func:`resolve_peer_python`).

    Returns
    -------
    dict
        ``python``, ``numpy``, ``dendromatics``, ``dendroptimized`` versions (None: absent).

    Raises
    ------
    ConfigError
        The interpreter is missing, does not start, or lacks dendromatics; the message
        names ``peers.threedfin.python`` and the install command. A dendromatics other
        than 0.7.0 only logs a warning (its defaults may differ from 3DFin 0.6.0's).
    """
    exe = resolve_peer_python(python)
    try:
        proc = subprocess.run(
            [str(exe), "-I", str(_RUNNER), "check"],
            capture_output=True,
            text=True,
            timeout=_CHECK_TIMEOUT_S,
            check=False,
        )
    except OSError as exc:
        raise ConfigError(
            f"{CONFIG_KEY} = {str(python)!r} cannot be started ({exc}); make the 3DFin "
            f"environment with {INSTALL_COMMAND}."
        ) from exc
    try:
        found = json.loads(proc.stdout.strip().splitlines()[-1]) if proc.returncode == 0 else None
    except (IndexError, json.JSONDecodeError):
        found = None
    if found is None:
        raise ConfigError(
            f"{CONFIG_KEY} = {str(python)!r} could not run the 3DFin peer (exit code "
            f"{proc.returncode}): {_tail(proc.stderr or proc.stdout)}. It needs numpy and "
            f"{REQUIREMENT}: {INSTALL_COMMAND}."
        )
    if found.get("dendromatics") is None:
        raise ConfigError(
            f"{CONFIG_KEY} = {str(python)!r} (Python {found.get('python')}) has no dendromatics "
            f"package, which holds 3DFin's algorithms. Install it with {INSTALL_COMMAND}."
        )
    if found["dendromatics"] != runner.DENDROMATICS_VERSION:
        log.warning(
            "%s has dendromatics %s; the peer is written for %s (3DFin %s), whose defaults it "
            "uses: results may differ from 3DFin's",
            python,
            found["dendromatics"],
            runner.DENDROMATICS_VERSION,
            runner.THREEDFIN_VERSION,
        )
    return found


def _run_logged(cmd: list[str], env: Mapping[str, str]) -> tuple[int, str]:
    """Run ``cmd``, logging its output line by line as it comes; return (exit code, tail)."""
    last: collections.deque[str] = collections.deque(maxlen=40)
    with subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(env),
        bufsize=1,
    ) as proc:
        assert proc.stdout is not None
        for line in proc.stdout:
            line = line.rstrip()
            last.append(line)
            log.info("3dfin: %s", line)
        returncode = proc.wait()
    return returncode, "\n".join(last)


def _tail(text: str, n: int = 1500) -> str:
    text = (text or "").strip()
    return text if len(text) <= n else "..." + text[-n:]


# --------------------------------------------------------------------------- running


def run_threedfin(
    xyz: np.ndarray,
    python: str | os.PathLike[str],
    *,
    threads: int | None = None,
    params: Mapping[str, Mapping[str, Any]] | None = None,
    workdir: str | os.PathLike[str] | None = None,
) -> ThreeDFinResult:
    """Run 3DFin's processing on a point cloud in the peer's own interpreter.

    Parameters
    ----------
    xyz
        (N, 3) float coordinates (m), z up, no NaN.
    python
        The peer interpreter (``peers.threedfin.python``), checked by
        :func:`check_peer_python` first.
    threads
        Limit for the numerical libraries of the peer process (``OMP_NUM_THREADS`` and
        friends); None leaves them at their default (all cores).
    params
        3DFin parameters by section; None: 3DFin's defaults
        (``threedfin_runner.DEFAULTS``), which the workflow always uses.
    workdir
        Folder for the temporary point and result files (default: the system's).

    Returns
    -------
    ThreeDFinResult

    Raises
    ------
    ConfigError
        The interpreter cannot run the peer (see :func:`check_peer_python`).
    PeerRunError
        The peer process failed (the message holds the end of its output).

    Notes
    -----
    The points go to the peer as a ``.npy`` (24 bytes per point); the peer holds
    3DFin's working arrays besides this process's own copy of ``xyz``: the rule's peak
    RSS, both processes together, was 1.15 GB for 3.5 M points (about 300 bytes per
    point). Time: about 20 s per million points on 2 cores (``docs/threedfin.md``).
    """
    versions = check_peer_python(python)
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must have shape (N, 3), got {xyz.shape}")
    if not np.isfinite(xyz).all():
        raise ValueError("xyz holds non-finite coordinates; drop them before running 3DFin")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if threads is not None:
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            env[var] = str(int(threads))
    tdir = Path(tempfile.mkdtemp(prefix="cubeseg-3dfin-", dir=workdir))
    try:
        points, out = tdir / "points.npy", tdir / "result.npz"
        np.save(points, xyz)
        cmd = [str(resolve_peer_python(python)), "-I", str(_RUNNER), "run", str(points), str(out)]
        if params is not None:
            (tdir / "params.json").write_text(json.dumps(params))
            cmd.append(str(tdir / "params.json"))
        log.info(
            "running 3DFin (dendromatics %s, dendroptimized %s) on %d points: %s",
            versions.get("dendromatics"),
            versions.get("dendroptimized"),
            len(xyz),
            " ".join(cmd),
        )
        t0 = time.perf_counter()
        returncode, tail = _run_logged(cmd, env)
        if returncode != 0 or not out.exists():
            raise PeerRunError(
                f"the 3DFin peer ({cmd[0]}) failed with exit code {returncode} on "
                f"{len(xyz)} points: {_tail(tail)}"
            )
        with np.load(out, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
        if str(arrays.pop("format", "")) != _FORMAT:
            raise FormatError(f"{out}: not a {_FORMAT} file; the peer runner is out of date.")
        info = json.loads(str(arrays.pop("info")))
        info["wall_seconds"] = round(time.perf_counter() - t0, 3)
    finally:
        shutil.rmtree(tdir, ignore_errors=True)
    return ThreeDFinResult(arrays=arrays, info=info)


# --------------------------------------------------------------------------- per point, per tree


def threedfin_point_labels(
    result: ThreeDFinResult, n_points: int, rows: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-point label columns of the scan from a 3DFin result.

    Parameters
    ----------
    result
        From :func:`run_threedfin`, run on the points ``rows`` of the scan.
    n_points
        Points of the scan.
    rows
        (M,) int64 scan row of each point given to 3DFin, in the order given.

    Returns
    -------
    stem_label
        (n_points,) uint8, 1 for 3DFin's stem points.
    stem_instance
        (n_points,) uint32, the tree of each stem point, 1..K in the order of 3DFin's tree
        ids (the rows of :func:`threedfin_tree_table`), 0 elsewhere.
    z0
        (n_points,) float32, 3DFin's height above its terrain model; NaN for points not
        given to 3DFin.
    """
    a = result.arrays
    stem_label = np.zeros(n_points, dtype=np.uint8)
    stem_instance = np.zeros(n_points, dtype=np.uint32)
    z0 = np.full(n_points, np.nan, dtype=np.float32)
    z0[rows] = a["z0"]
    if len(a["stem_index"]):
        at = rows[a["stem_index"]]
        stem_label[at] = 1
        stem_instance[at] = (np.searchsorted(a["section_tree"], a["stem_tree"]) + 1).astype(
            np.uint32
        )
    return stem_label, stem_instance, z0


def scanner_to_file_frame(
    xyz: np.ndarray,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    yaw_deg: float = 0.0,
    pose: Mapping[str, Sequence[float]] | None = None,
) -> np.ndarray:
    """Scanner-frame coordinates (the spherical Parquet's x, y, z) back to the scan file's.

    The inverse of the spherical stage's transform (``docs/spherical.md``):
    ``p_local = Rz(yaw) p' + origin``, then ``p_file = R(q) p_local + t`` for an E57/PTX
    pose ``{"rotation": [w, x, y, z], "translation": [x, y, z]}``.

    Parameters
    ----------
    xyz
        (N, 3) scanner-frame coordinates.
    origin, yaw_deg, pose
        As recorded in the Parquet's ``cubeseg.origin``, ``cubeseg.yaw_deg`` and
        ``cubeseg.pose`` metadata.

    Returns
    -------
    numpy.ndarray
        (N, 3) float64 coordinates of the scan file (those of the labelled LAZ).
    """
    p = np.array(xyz, dtype=np.float64, ndmin=2)
    if yaw_deg:
        c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
        x, y = p[:, 0].copy(), p[:, 1].copy()
        p[:, 0], p[:, 1] = c * x - s * y, s * x + c * y
    p += np.asarray(origin, dtype=np.float64)
    if pose:
        rot = quaternion_to_matrix(np.asarray(pose["rotation"], dtype=np.float64))
        p = p @ rot.T + np.asarray(pose["translation"], dtype=np.float64)
    return p


def _base_point(a: Mapping[str, np.ndarray], i: int, tree_row: np.ndarray) -> np.ndarray:
    """Where 3DFin's stem ``i`` meets its ground (z0 = 0), in the scanner frame.

    3DFin's tree table row: id, PCA1 direction (3), stem centroid (3), mean z - z0 of the
    stripe points (the ground's z at the stem), deviation. From the lowest section whose
    circle passes the tests 3DFin's locator applies (a circle, tilt-outlier score below
    0.3, sector occupancy above 30 %), the point goes down the axis direction to z0 = 0;
    without one, it is the axis itself at z0 = 0 (the axis passes through the centroid of
    the seen side of the stem, so it lies up to 2r/pi towards the scanner).
    """
    v = tree_row[1:4] if tree_row[3] >= 0 else -tree_row[1:4]
    if abs(v[2]) < 1e-9:
        v = np.array([0.0, 0.0, 1.0])
    ground_z = tree_row[7]
    ok = (a["R"][i] > 0) & (a["outliers"][i] < 0.3) & (a["sector_perct"][i] > 30.0)
    if ok.any():
        j = int(np.flatnonzero(ok)[0])
        h = float(a["sections"][j])
        start = np.array([a["X_c"][i, j], a["Y_c"][i, j], ground_z + h])
        return start - v * (h / v[2])
    c = tree_row[4:7]
    return c + v * ((ground_z - c[2]) / v[2])


def _dbh_reason(a: Mapping[str, np.ndarray], i: int) -> str:
    """Why 3DFin gave tree row ``i`` no DBH, from its quality figures near 1.3 m.

    3DFin's locator takes the section nearest 1.3 m and its neighbours; it gives a DBH
    only when each has a circle, a tilt-outlier score below 0.3, a sector occupancy above
    30 % and radii that agree. The reason lists the criteria that failed.
    """
    bh = int(a["bh_section"])
    lo, hi = max(0, bh - 1), min(a["sections"].shape[0], bh + 2)
    heights = a["sections"][lo:hi]
    span = f"{heights.min():.1f}-{heights.max():.1f} m"
    r = a["R"][i, lo:hi]
    k = len(r)
    failed = []
    if (r <= 0).any():
        failed.append(f"no circle fitted in {int((r <= 0).sum())} of {k} sections")
    bad_tilt = int((a["outliers"][i, lo:hi] >= 0.3).sum())
    if bad_tilt:
        failed.append(f"tilt outlier score >= 0.3 in {bad_tilt} of {k}")
    bad_sector = int((a["sector_perct"][i, lo:hi] <= 30.0).sum())
    if bad_sector:
        failed.append(f"sector occupancy <= 30 % in {bad_sector} of {k}")
    if not failed:
        failed.append("their radii disagree")
    return f"3DFin's check rejected the sections at {span}: " + "; ".join(failed)


def threedfin_tree_table(
    result: ThreeDFinResult,
    stem_xyz: np.ndarray,
    stem_instance: np.ndarray,
    stem_z0: np.ndarray,
    *,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    yaw_deg: float = 0.0,
    pose: Mapping[str, Sequence[float]] | None = None,
) -> pd.DataFrame:
    """One row per 3DFin tree, in the columns of :data:`cubeseg.inventory.table.INVENTORY_COLUMNS`.

    Parameters
    ----------
    result
        From :func:`run_threedfin` (scanner-frame coordinates).
    stem_xyz, stem_instance, stem_z0
        The stem points (scanner frame), their ``stem_instance`` (1..K) and 3DFin's
        normalised height.
    origin, yaw_deg, pose
        The spherical Parquet's transform, to write positions in the scan file's
        coordinates (see :func:`scanner_to_file_frame`).

    Returns
    -------
    pandas.DataFrame
        ``tree_id`` (= ``stem_instance``), ``x, y, z`` (3DFin's tree locator at 1.3 m: the
        circle centre when it gives a DBH, its axis otherwise), ``base_x, base_y, base_z``
        (the stem at 3DFin's ground, z0 = 0, see :func:`_base_point`), ``dbh_m`` (NaN when 3DFin gives none),
        ``dbh_method`` (``3dfin``), ``dbh_reason``, ``fit_residual_m`` (NaN: 3DFin reports
        none), ``fit_points`` (stem points in 3DFin's breast-height section), ``arc_deg``
        (3DFin's sector occupancy there x 360 degrees; NaN when the section had too few
        points), ``seen_height_m`` (highest stem point above 3DFin's ground),
        ``distance_m`` (horizontal, from the scanner), ``n_stem_points`` and
        ``mean_stem_prob`` (NaN).
    """
    a = result.arrays
    k = len(a["section_tree"])
    ids = np.arange(1, k + 1)
    counts = np.bincount(stem_instance, minlength=k + 1)[1:]
    seen = np.full(k, np.nan)
    if len(stem_instance):
        np.fmax.at(seen, stem_instance.astype(np.int64) - 1, stem_z0.astype(np.float64))
    rows = {float(t): j for j, t in enumerate(a["tree_vector"][:, 0])} if k else {}
    base = np.array(
        [
            _base_point(a, i, a["tree_vector"][rows[float(t)]])
            for i, t in enumerate(a["section_tree"])
        ]
    ).reshape(k, 3)
    loc = np.asarray(a["tree_locations"], dtype=np.float64).reshape(k, 3)
    dbh = np.asarray(a["dbh"], dtype=np.float64)
    bh = int(a["bh_section"])
    has_fit = (a["check_circle"][:, bh] != 2) if k else np.zeros(0, bool)
    arc = np.where(has_fit, a["sector_perct"][:, bh] * 3.6, np.nan) if k else np.zeros(0)
    loc_file = scanner_to_file_frame(loc, origin, yaw_deg, pose)
    base_file = scanner_to_file_frame(base, origin, yaw_deg, pose)
    table = pd.DataFrame(
        {
            "tree_id": ids.astype(np.int64),
            "x": loc_file[:, 0],
            "y": loc_file[:, 1],
            "z": loc_file[:, 2],
            "base_x": base_file[:, 0],
            "base_y": base_file[:, 1],
            "base_z": base_file[:, 2],
            "dbh_m": np.where(dbh > 0, dbh, np.nan),
            "dbh_method": [PEER_NAME] * k,
            "dbh_reason": ["" if dbh[i] > 0 else _dbh_reason(a, i) for i in range(k)],
            "fit_residual_m": np.full(k, np.nan),
            "fit_points": np.asarray(a["bh_points"], dtype=np.int64),
            "arc_deg": arc.astype(np.float64),
            "seen_height_m": seen,
            "distance_m": np.hypot(loc[:, 0], loc[:, 1]),
            "n_stem_points": counts.astype(np.int64),
            "mean_stem_prob": np.full(k, np.nan),
        }
    )
    return table[list(INVENTORY_COLUMNS)]


# --------------------------------------------------------------------------- the rule


def _read_points(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """x, y, z (scanner frame), valid and the transform metadata of a spherical Parquet
    (opened and checked once by :func:`cubeseg.io.stores.open_spherical`)."""
    need = ("x", "y", "z", "valid")
    sph = open_spherical(path, columns=need)
    table = sph.parquet.read(columns=list(need))
    xyz = np.column_stack([table.column(c).to_numpy() for c in ("x", "y", "z")])
    valid = table.column("valid").to_numpy().astype(bool)
    meta = sph.metadata
    frame = {
        "origin": json.loads(meta.get("cubeseg.origin", "[0, 0, 0]")),
        "yaw_deg": float(meta.get("cubeseg.yaw_deg", "0.0")),
        "pose": json.loads(meta.get("cubeseg.pose", "null")),
    }
    return xyz.astype(np.float64, copy=False), valid, frame


def run_summary(
    n: int, rows: np.ndarray, stem: np.ndarray, table: pd.DataFrame, info: Mapping[str, Any]
) -> dict[str, Any]:
    """What a 3DFin rule returns: ``n_points``, ``n_given`` (valid points given), ``n_stem``,
    ``n_trees``, ``n_dbh``, ``seconds`` (the peer's own), ``status`` and ``area_warning``."""
    return {
        "n_points": n,
        "n_given": len(rows),
        "n_stem": len(stem),
        "n_trees": len(table),
        "n_dbh": int(table["dbh_m"].notna().sum()),
        "seconds": info.get("seconds"),
        "status": info.get("status"),
        "area_warning": bool(info.get("area_warning")),
    }


def _write_csv(table: pd.DataFrame, path: str | os.PathLike[str]) -> None:
    with atomic_output(path) as tmp:
        table.to_csv(tmp, index=False, float_format="%.6f")


def label_scan_threedfin(
    spherical_parquet: str | os.PathLike[str],
    scan_path: str | os.PathLike[str],
    out_laz: str | os.PathLike[str],
    out_inventory: str | os.PathLike[str],
    *,
    python: str | os.PathLike[str],
    scan_index: int | None = None,
    engine: str = "auto",
    threads: int | None = None,
    las_classes: Mapping[str, Any] | None = None,
    ground_parquet: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Run 3DFin on a scan and write its labelled LAZ and tree table (rule ``threedfin``).

    Parameters
    ----------
    spherical_parquet
        ``results/spherical/{scan}.parquet``: the valid points' x, y, z (scanner frame)
        are what 3DFin gets; invalid points are never stem.
    scan_path
        The source scan, copied point by point to ``out_laz`` (as the reproject rule does).
    out_laz
        ``results/labeled/3dfin/{scan}.laz``: the scan plus ``stem_prob`` (float32, 1/0;
        NaN for invalid points), ``stem_label`` (uint8), ``stem_instance`` (uint32, 0 =
        not stem) and ``threedfin_z0`` (float32). Written atomically.
    out_inventory
        ``results/inventory/3dfin/{scan}.csv`` (:func:`threedfin_tree_table`), atomically.
    python
        The peer interpreter (``peers.threedfin.python``).
    scan_index, engine
        See :func:`cubeseg.io.lasout.write_labeled_las`.
    threads
        Thread limit of the peer process (the rule's ``threads``).
    las_classes
        Config ``reprojection.las_classes``: the LAS classes written, as the reproject
        rule writes them (see :func:`cubeseg.io.lasout.write_labeled_las`); None leaves
        ``classification`` as in the source.
    ground_parquet
        ``results/ground/{scan}.parquet``, whose ground points get class 2 under
        ``las_classes`` (3DFin's labels are not changed by it); None: no class 2.

    Returns
    -------
    dict
        ``n_points``, ``n_given`` (valid points given to 3DFin), ``n_stem``, ``n_trees``,
        ``n_dbh``, ``seconds`` (the peer's own time), ``status`` (``ok`` or ``no_trees``)
        and 3DFin's ``area_warning``.

    Notes
    -----
    Memory in this process: about 60 bytes per point (coordinates, valid flag, the output
    columns) plus the LAZ copy's chunk buffers; the peer process's is in
    :func:`run_threedfin`. When 3DFin finds no stem it does not fail here: nothing is
    stem and the tree table has its header only (logged).
    """
    xyz, valid, frame = _read_points(spherical_parquet)
    n = len(valid)
    rows = np.flatnonzero(valid & np.isfinite(xyz).all(axis=1))
    result = run_threedfin(xyz[rows], python, threads=threads)
    info = result.info
    if info.get("status") != "ok":
        log.warning("3DFin found no tree in %s: %s", scan_path, info.get("reason"))
    if info.get("area_warning"):
        log.warning(
            "3DFin's terrain check: the normalised ground covers %.1f %% less or more than the "
            "cloud (3DFin warns above 10 %%; its cloth resolution may not fit the terrain)",
            info.get("area_discrepancy_pct", float("nan")),
        )
    stem_label, stem_instance, z0 = threedfin_point_labels(result, n, rows)
    stem = np.flatnonzero(stem_label)
    table = threedfin_tree_table(result, xyz[stem], stem_instance[stem], z0[stem], **frame)
    del xyz
    stem_prob = stem_label.astype(np.float32)
    stem_prob[~valid] = np.nan
    ground = None
    if ground_parquet is not None and las_classes is not None:
        from cubeseg.io.stores import read_ground

        ground = read_ground(ground_parquet, n)[0]
    write_labeled_las(
        scan_path,
        out_laz,
        {
            "stem_prob": stem_prob,
            "stem_label": stem_label,
            "stem_instance": stem_instance,
            "threedfin_z0": z0,
        },
        engine=engine,
        scan_index=scan_index,
        las_classes=las_classes,
        ground=ground,
    )
    _write_csv(table, out_inventory)
    summary = run_summary(n, rows, stem, table, info)
    log.info(
        "3DFin on %s: %d of %d points given, %d stem points, %d trees (%d with a DBH), %.1f s "
        "in the peer (%s)",
        Path(scan_path).name,
        summary["n_given"],
        n,
        summary["n_stem"],
        summary["n_trees"],
        summary["n_dbh"],
        float(info.get("seconds") or 0.0),
        json.dumps(info.get("timings", {})),
    )
    return summary
