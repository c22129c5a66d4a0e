"""Scanner poses: quaternions, rotation matrices, applying a pose to a chunk of points, and
the station pose file ``{scan}.pose.json`` of a synthetic scan.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from cubeseg.errors import FormatError
from cubeseg.io.files import atomic_output

__all__ = [
    "POSE_FRAMES",
    "StationPose",
    "apply_pose",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "read_station_pose",
    "write_station_pose",
]


def quaternion_to_matrix(q: np.ndarray | list[float]) -> np.ndarray:
    """Return the 3x3 rotation matrix of a quaternion ``[w, x, y, z]`` (normalised first)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(r: np.ndarray) -> list[float]:
    """Return the quaternion ``[w, x, y, z]`` (w >= 0) of a 3x3 rotation matrix."""
    m = np.asarray(r, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    qa = np.asarray(q)
    qa /= np.linalg.norm(qa)
    if qa[0] < 0:
        qa = -qa
    return [float(v) for v in qa]


def apply_pose(chunk: dict[str, np.ndarray], rotation: np.ndarray, translation: np.ndarray) -> None:
    """In place: p <- R p + t for the x, y, z arrays of a chunk."""
    x, y, z = chunk["x"], chunk["y"], chunk["z"]
    r = rotation
    nx = r[0, 0] * x + r[0, 1] * y + r[0, 2] * z + translation[0]
    ny = r[1, 0] * x + r[1, 1] * y + r[1, 2] * z + translation[1]
    nz = r[2, 0] * x + r[2, 1] * y + r[2, 2] * z + translation[2]
    chunk["x"], chunk["y"], chunk["z"] = nx, ny, nz


#: Frames a station pose file can be written in: the scan's own (scanner at the origin)
#: or the plot's (the scene frame of a synthetic plot, shared by its stations).
POSE_FRAMES = ("scanner", "plot")

# Keys read_station_pose needs; the others a pose file holds are the truth behind it.
_REQUIRED_KEYS = ("frame", "origin", "yaw_deg", "rotation")


@dataclass(frozen=True)
class StationPose:
    """The estimated pose of a station in its pose file's frame.

    Attributes
    ----------
    frame
        ``"scanner"`` or ``"plot"`` (:data:`POSE_FRAMES`).
    origin
        (3,) float64: the scanner's position in the file's coordinates (m).
    yaw_deg
        Azimuth of the scanner's x axis in the file's frame (deg, counter-clockwise
        from +x).
    rotation
        (3, 3) float64: scanner-frame directions to the file's frame, so that a point is
        ``rotation @ p_scanner + origin``.
    """

    frame: str
    origin: np.ndarray
    yaw_deg: float
    rotation: np.ndarray


def write_station_pose(path: str | os.PathLike[str], pose: Mapping) -> None:
    """Write a station pose (a JSON object: plain numbers and lists) atomically."""
    text = json.dumps(dict(pose), indent=2) + "\n"
    with atomic_output(path) as tmp:
        tmp.write_text(text)


def _pose_error(path, what: str) -> FormatError:
    return FormatError(
        f"pose file {path}: {what}. Expected a JSON object with {', '.join(_REQUIRED_KEYS)} "
        "(origin 3 numbers, rotation 3 rows of 3 numbers); rerun the synthetic_scan rule "
        "for this scan, or fix the file."
    )


def _numbers(path, key: str, value, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as finite float64 of ``shape``; else the pose file's FormatError."""
    what = {(): "a number", (3,): "3 numbers", (3, 3): "3 rows of 3 numbers"}[shape]
    try:
        flat = np.ravel(np.asarray(value, dtype=object))
    except ValueError:  # ragged nesting
        flat = [None]
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in flat):
        arr = np.asarray(value, dtype=np.float64)
        if arr.shape == shape and np.all(np.isfinite(arr)):
            return arr
    raise _pose_error(path, f"{key}={value!r} is not {what}")


def _load_object(path) -> dict:
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise _pose_error(path, f"not JSON ({exc})") from None
    if not isinstance(data, dict):
        raise _pose_error(path, f"holds a JSON {type(data).__name__}, not an object")
    missing = [k for k in _REQUIRED_KEYS if k not in data]
    if missing:
        raise _pose_error(path, f"missing key(s) {', '.join(missing)}")
    return data


def read_station_pose(path: str | os.PathLike[str]) -> StationPose:
    """Read and check a station pose file (as :func:`write_station_pose` writes it).

    Raises
    ------
    FormatError
        The file is not a JSON object, lacks ``frame``, ``origin``, ``yaw_deg`` or
        ``rotation``, names another frame than :data:`POSE_FRAMES`, or holds a value of
        the wrong shape, a non-finite number, or a rotation that is not one (orthonormal,
        determinant 1, to 1e-6) or disagrees with ``yaw_deg`` (by more than 0.01 deg).
    OSError
        The file cannot be opened.
    """
    data = _load_object(path)
    if data["frame"] not in POSE_FRAMES:
        raise _pose_error(path, f"frame={data['frame']!r} is none of {', '.join(POSE_FRAMES)}")
    origin = _numbers(path, "origin", data["origin"], (3,))
    yaw = float(_numbers(path, "yaw_deg", data["yaw_deg"], ()))
    rot = _numbers(path, "rotation", data["rotation"], (3, 3))
    if not (np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) and np.linalg.det(rot) > 0):
        raise _pose_error(path, "rotation is not a rotation matrix (orthonormal, det 1)")
    x_yaw = math.degrees(math.atan2(rot[1, 0], rot[0, 0]))
    if abs((x_yaw - yaw + 180.0) % 360.0 - 180.0) > 0.01:
        raise _pose_error(
            path, f"yaw_deg={yaw!r} disagrees with the rotation's x axis (azimuth {x_yaw:.4f})"
        )
    return StationPose(frame=str(data["frame"]), origin=origin, yaw_deg=yaw, rotation=rot)
