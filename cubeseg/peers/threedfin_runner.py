"""3DFin's standard processing on one point cloud, run with the peer's own interpreter.

This file is run as a separate process by :mod:`cubeseg.peers.threedfin`, with the
interpreter of the ``.venv-3dfin`` virtual environment (``make env-3dfin``), which holds
``dendromatics`` (3DFin's algorithms, GPL-3.0-or-later). It imports only the standard
library, numpy and, inside :func:`run`, dendromatics: it calls 3DFin's functions in the
order and with the parameters of 3DFin 0.6.0 (the release built on dendromatics 0.7.0),
and copies none of their code.

Usage (the peer interpreter, ``-I`` so that nothing of cubeseg's environment leaks in)::

    python -I threedfin_runner.py check
    python -I threedfin_runner.py run POINTS.npy OUT.npz

``check`` prints a JSON object with the versions of Python, numpy, dendromatics and
dendroptimized. ``run`` reads an (N, 3) float64 array of x, y, z (m, z up) and writes
``OUT.npz`` (keys in :data:`OUTPUT_KEYS`, see ``docs/threedfin.md``). Importing this module
needs numpy only, so cubeseg can read :data:`DEFAULTS` from its own environment.
"""

from __future__ import annotations

import json
import platform
import sys
import time
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

#: Format tag of the ``.npz`` this runner writes.
FORMAT = "cubeseg-threedfin-run-1"

#: The 3DFin release whose default parameters :data:`DEFAULTS` holds, and its dendromatics.
THREEDFIN_VERSION = "0.6.0"
DENDROMATICS_VERSION = "0.7.0"

#: 3DFin 0.6.0's defaults (``FinConfiguration()``: what its GUI shows and its CLI uses
#: for a parameter the .ini leaves out), by 3DFin's own section and name.
DEFAULTS: dict[str, dict[str, Any]] = {
    "basic": {
        "upper_limit": 3.5,
        "lower_limit": 0.7,
        "number_of_iterations": 2,
        "res_cloth": 0.45,
    },
    "advanced": {
        "maximum_diameter": 1.0,
        "stem_search_diameter": 2.0,
        "minimum_height": 0.3,
        "maximum_height": 25.0,
        "section_len": 0.2,
        "section_wid": 0.05,
    },
    "expert": {
        "res_xy_stripe": 0.02,
        "res_z_stripe": 0.02,
        "number_of_points": 1000,
        "verticality_scale_stripe": 0.1,
        "verticality_thresh_stripe": 0.7,
        "height_range": 0.7,
        "res_xy": 0.035,
        "res_z": 0.035,
        "minimum_points": 20,
        "verticality_scale_stems": 0.1,
        "verticality_thresh_stems": 0.7,
        "maximum_d": 15.0,
        "distance_to_axis": 1.5,
        "res_heights": 0.3,
        "maximum_dev": 25.0,
        "number_points_section": 80,
        "diameter_proportion": 0.5,
        "minimum_diameter": 0.09,
        "point_threshold": 5,
        "point_distance": 0.02,
        "number_sectors": 16,
        "m_number_sectors": 9,
        "circle_width": 0.02,
    },
    "misc": {"is_normalized": False, "is_noisy": False},
}

#: Keys of the output ``.npz``.
OUTPUT_KEYS: tuple[str, ...] = (
    "format",
    "info",
    "z0",
    "stem_index",
    "stem_tree",
    "tree_vector",
    "section_tree",
    "sections",
    "bh_section",
    "X_c",
    "Y_c",
    "R",
    "check_circle",
    "sector_perct",
    "n_points_in",
    "outliers",
    "bh_points",
    "dbh",
    "tree_locations",
    "tree_heights",
)

#: Breast height (m above ground), as 3DFin's tree locator uses it.
BREAST_HEIGHT_M = 1.3
#: Digits per coordinate of dendromatics' voxel codes (3DFin's fixed value).
_N_DIGITS = 5

# dendromatics raises ValueError with these messages when a cloud holds no stem to work on
_NO_STEM_MESSAGES = (
    "No vertical clusters",
    "No stems were found",
    "too small to be considered potential stems",
    "need at least one array to concatenate",
)


def versions() -> dict[str, str | None]:
    """Versions of Python, numpy, dendromatics and dendroptimized (None: not installed)."""
    out: dict[str, str | None] = {"python": platform.python_version(), "numpy": np.__version__}
    for name in ("dendromatics", "dendroptimized"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


class _NoStems(ValueError):
    """Nothing for a step of 3DFin to work on (dendromatics crashes on empty input)."""


def _is_no_stem(exc: BaseException) -> bool:
    if isinstance(exc, _NoStems):
        return True
    return isinstance(exc, ValueError) and any(m in str(exc) for m in _NO_STEM_MESSAGES)


def _nonempty(points: np.ndarray, what: str) -> np.ndarray:
    if not len(points):
        raise _NoStems(f"no point {what}")
    return points


def _empty(n: int, z0: np.ndarray, info: dict[str, Any]) -> dict[str, Any]:
    """The output of a cloud in which 3DFin finds no tree."""
    zero2 = np.zeros((0, 0))
    return {
        "z0": z0,
        "stem_index": np.zeros(0, dtype=np.int64),
        "stem_tree": np.zeros(0, dtype=np.int64),
        "tree_vector": np.zeros((0, 9)),
        "section_tree": np.zeros(0, dtype=np.int64),
        "sections": np.zeros(0),
        "bh_section": np.int64(-1),
        **{k: zero2 for k in ("X_c", "Y_c", "R", "check_circle", "sector_perct")},
        **{k: zero2 for k in ("n_points_in", "outliers")},
        "bh_points": np.zeros(0, dtype=np.int64),
        "dbh": np.zeros(0),
        "tree_locations": np.zeros((0, 3)),
        "tree_heights": np.zeros((0, 5)),
        "info": info,
    }


def run(xyz: np.ndarray, params: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """3DFin's standard processing of one cloud (3DFin 0.6.0's ``FinProcessing.process``).

    Steps, each a dendromatics call with 3DFin's parameters: cloth-simulation DTM
    (``generate_dtm``, ``clean_cloth``, ``complete_dtm``) and normalised heights z0; stems in
    the stripe ``lower_limit < z0 < upper_limit`` (``verticality_clustering``); axes and
    individualisation of the whole cloud (``individualize_trees``); the stem points, i.e.
    the points within ``stem_search_diameter / 2`` of an axis between ``minimum_height``
    and ``maximum_height`` that pass the same verticality clustering; circle fits at
    sections every ``section_len`` (``compute_sections``, ``tilt_detection``); DBH and
    location at 1.3 m (``tree_locator``).

    Parameters
    ----------
    xyz
        (N, 3) float64 coordinates (m), z up. No NaN.
    params
        3DFin's parameters by section (default :data:`DEFAULTS`).

    Returns
    -------
    dict
        The arrays of :data:`OUTPUT_KEYS` (``info``: a dict of versions, parameters,
        timings, tree counts and 3DFin's terrain warning).

    Notes
    -----
    ``stem_index`` is the row in ``xyz`` of every stem point: the index travels as an
    extra last column through the stem clustering, which reads only x, y, z and appends
    its own columns, so 3DFin's own stem points are unchanged. ``tree_locator`` expects
    row ``i`` of the section arrays and of the tree table to be the same tree; it gets
    the rows of the tree table of the trees that have stem points, in the order of the
    section arrays (3DFin passes the whole tree table; both are the same whenever every
    tree keeps stem points).
    """
    import dendromatics as dm

    p = params or DEFAULTS
    b, a, e = p["basic"], p["advanced"], p["expert"]
    t_all = time.perf_counter()
    timings: dict[str, float] = {}

    def lap(name: str, t0: float) -> float:
        timings[name] = round(time.perf_counter() - t0, 3)
        return time.perf_counter()

    xyz = np.array(xyz, dtype=np.float64, order="C")  # writable: CSF rejects read-only input
    n = len(xyz)
    info: dict[str, Any] = {"versions": versions(), "params": p, "n_points": n}
    t = time.perf_counter()
    coords, z0_out = _normalised(dm, xyz, b, info)
    del xyz
    t = lap("dtm_and_normalisation", t)
    try:
        stems, stem_index, tree_vector, tree_heights = _stem_points(dm, coords, p, lap)
    except ValueError as exc:
        if not _is_no_stem(exc):
            raise
        info.update(status="no_trees", reason=str(exc), timings=timings)
        info["seconds"] = round(time.perf_counter() - t_all, 3)
        return _empty(n, z0_out, info)
    del coords
    t = time.perf_counter()
    out = _sections_and_dbh(dm, stems, tree_vector, a, e)
    t = lap("sections_and_dbh", t)
    info.update(
        status="ok",
        reason="",
        timings=timings,
        n_trees_axes=int(len(tree_vector)),
        n_trees_stems=int(len(out["section_tree"])),
        n_stem_points=int(len(stem_index)),
        n_dbh=int(np.count_nonzero(out["dbh"] > 0)),
    )
    info["seconds"] = round(time.perf_counter() - t_all, 3)
    return {
        "z0": z0_out,
        "stem_index": stem_index,
        "stem_tree": stems[:, 4].astype(np.int64),
        "tree_vector": tree_vector,
        **out,
        "tree_heights": tree_heights,
        "info": info,
    }


def _normalised(
    dm: Any, xyz: np.ndarray, b: dict[str, Any], info: dict[str, Any]
) -> tuple[np.ndarray, np.ndarray]:
    """The DTM (cloth simulation) and the normalised heights: ``(x, y, z, z0)`` and z0.

    Adds 3DFin's terrain check to ``info`` (``area_warning``, ``area_discrepancy_pct``,
    ``area_m2``).
    """
    _, _, vox_ground = dm.voxelate(xyz, 1, 2000, _N_DIGITS, with_n_points=False)
    cloud_shape = int(vox_ground.shape[0])
    del vox_ground
    cloth_nodes = dm.generate_dtm(xyz, cloth_resolution=b["res_cloth"])
    dtm = dm.clean_cloth(cloth_nodes)  # 3DFin exports complete_dtm(dtm); heights use this
    z0 = dm.normalize_heights(xyz, dtm)
    coords = np.column_stack([xyz, z0])
    warn, discrepancy = dm.check_normalization_discrepancy(coords[:, [0, 1, 3]], cloud_shape)
    info.update(area_warning=bool(warn), area_discrepancy_pct=float(discrepancy))
    info["area_m2"] = cloud_shape
    return coords, z0.astype(np.float32)


def _stem_points(
    dm: Any, coords: np.ndarray, p: dict[str, dict[str, Any]], lap: Any
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Stripe, individualisation and the stem points: ``(stems, stem_index, tree_vector,
    tree_heights)``; raises dendromatics' ValueError when no stem is found."""
    b, a, e = p["basic"], p["advanced"], p["expert"]
    vertical = (
        e["verticality_scale_stripe"], e["verticality_thresh_stripe"], e["number_of_points"],
        b["number_of_iterations"], e["res_xy_stripe"], e["res_z_stripe"], _N_DIGITS,
    )  # fmt: skip
    t = time.perf_counter()
    in_stripe = (coords[:, 3] > b["lower_limit"]) & (coords[:, 3] < b["upper_limit"])
    stripe = _nonempty(coords[in_stripe, 0:4], "lies in the stripe")
    clust_stripe = dm.verticality_clustering(stripe, *vertical)
    del stripe
    t = lap("stripe", t)
    assigned_cloud, tree_vector, tree_heights = dm.individualize_trees(
        coords,
        clust_stripe,
        resolution_z=e["res_z"],
        resolution_xy=e["res_xy"],
        stripe_lower_limit=b["lower_limit"],
        stripe_upper_limit=b["upper_limit"],
        h_range=e["height_range"],
        d_max=e["maximum_d"],
        min_points=e["minimum_points"],
        d=e["distance_to_axis"],
        max_dev=e["maximum_dev"],
        resolution_heights=e["res_heights"],
        n_digits=_N_DIGITS,
        X_field=0,
        Y_field=1,
        Z_field=2,
        tree_id_field=-1,
    )
    del clust_stripe
    t = lap("individualisation", t)
    near = (
        (assigned_cloud[:, 5] < a["stem_search_diameter"] / 2.0)
        & (assigned_cloud[:, 3] > a["minimum_height"])
        & (assigned_cloud[:, 3] < a["maximum_height"] + a["section_wid"])
    )
    index = np.flatnonzero(near).astype(np.float64)
    candidates = _nonempty(np.column_stack([assigned_cloud[near], index]), "is near an axis")
    del assigned_cloud, index
    clustered = dm.verticality_clustering(candidates, *vertical)
    del candidates
    stems = clustered[:, 0:6]
    stem_index = clustered[:, 6].astype(np.int64)
    lap("stem_points", t)
    return stems, stem_index, tree_vector, tree_heights


def _sections_and_dbh(
    dm: Any, stems: np.ndarray, tree_vector: np.ndarray, a: dict[str, Any], e: dict[str, Any]
) -> dict[str, Any]:
    """Circle fits at sections, tilt outliers, and DBH and location at breast height."""
    sections = np.arange(a["minimum_height"], a["maximum_height"], a["section_len"])
    X_c, Y_c, R, check_circle, _, sector_perct, n_points_in = dm.compute_sections(
        stems,
        sections,
        a["section_wid"],
        e["diameter_proportion"],
        e["point_threshold"],
        e["minimum_diameter"] / 2.0,
        a["maximum_diameter"] / 2.0,
        e["point_distance"],
        e["number_points_section"],
        e["number_sectors"],
        e["m_number_sectors"],
        e["circle_width"],
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        outliers = dm.tilt_detection(X_c, Y_c, R, sections, w_1=3, w_2=1)
    section_tree = np.unique(stems[:, 4])
    rows = {float(tid): i for i, tid in enumerate(tree_vector[:, 0])}
    tree_rows = tree_vector[[rows[float(tid)] for tid in section_tree]]
    dbh, tree_locations = dm.tree_locator(
        sections, X_c, Y_c, tree_rows, sector_perct, R, outliers, 0, 1, 2
    )
    bh = int(np.argmin(np.abs(sections - BREAST_HEIGHT_M)))
    in_bh = (stems[:, 3] >= sections[bh]) & (stems[:, 3] < sections[bh] + a["section_wid"])
    pos = np.searchsorted(section_tree, stems[in_bh, 4])
    bh_points = np.bincount(pos, minlength=len(section_tree)).astype(np.int64)
    return {
        "section_tree": section_tree.astype(np.int64),
        "sections": sections,
        "bh_section": np.int64(bh),
        "X_c": X_c,
        "Y_c": Y_c,
        "R": R,
        "check_circle": check_circle,
        "sector_perct": sector_perct,
        "n_points_in": n_points_in,
        "outliers": outliers,
        "bh_points": bh_points,
        "dbh": dbh[:, 0].astype(np.float64),
        "tree_locations": tree_locations,
    }


def _write(out: Path, result: dict[str, Any]) -> None:
    arrays = {k: v for k, v in result.items() if k != "info"}
    arrays["format"] = np.array(FORMAT)
    arrays["info"] = np.array(json.dumps(result["info"]))
    tmp = out.with_name(out.name + ".part")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    tmp.replace(out)


def main(argv: list[str]) -> int:
    """Command line: ``check`` or ``run POINTS.npy OUT.npz [PARAMS.json]``."""
    if argv[:1] == ["check"]:
        print(json.dumps(versions()))
        return 0
    if argv[:1] == ["run"] and len(argv) in (3, 4):
        xyz = np.load(argv[1])
        params = json.loads(Path(argv[3]).read_text()) if len(argv) == 4 else None
        result = run(xyz, params)
        _write(Path(argv[2]), result)
        print(json.dumps(result["info"]))
        return 0
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
